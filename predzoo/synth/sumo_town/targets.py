"""Thinning a scene's prediction targets to fewer per agent, so that a split of many scenes costs an
epoch about as much as one of few.

Targets of one agent half a second apart are nearly the same trajectory: for training they add little
beyond their agent, and for testing they are not independent draws. A preset with ``target_every_s``
keeps, for each agent of a scene, one target per window of that many seconds of its eligible frames
(counted from its first), drawn uniformly within the window from a generator seeded by the run's seed
and the scene's name: the choice is reproducible and does not favour an agent's first or last frames.
"""

from __future__ import annotations

import hashlib
from collections import defaultdict

import numpy as np

from predzoo.synth.nuscenes_format import SceneRecord


def thin_targets(
    scene: SceneRecord, targets: list[tuple[str, int]], every_s: float, seed: int
) -> list[tuple[str, int]]:
    """The (agent key, frame) ``targets`` of ``scene`` thinned to one per agent per ``every_s`` seconds,
    in their original order."""
    if every_s <= 0:
        raise ValueError(f"target_every_s must be positive, got {every_s}")
    times_s = (np.asarray(scene.timestamps_us, np.int64) - int(scene.timestamps_us[0])) / 1e6
    digest = hashlib.sha256(f"{seed}/{scene.name}".encode()).digest()
    rng = np.random.default_rng(int.from_bytes(digest[:8], "little"))
    frames: dict[str, list[int]] = defaultdict(list)
    for key, frame in targets:
        frames[key].append(frame)
    kept: set[tuple[str, int]] = set()
    for key in sorted(frames):  # a fixed order of draws, whatever order the targets came in
        own = np.asarray(sorted(frames[key]))
        window = np.floor((times_s[own] - times_s[own[0]]) / every_s + 1e-9).astype(int)
        for w in np.unique(window):
            choices = own[window == w]
            kept.add((key, int(choices[rng.integers(len(choices))])))
    return [t for t in targets if t in kept]
