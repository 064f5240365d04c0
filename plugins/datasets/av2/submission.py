"""The AV2 motion-forecasting challenge's submission parquet, written through ``av2``'s own
:class:`~av2.datasets.motion_forecasting.eval.submission.ChallengeSubmission` (so the file is what the
challenge server reads, whatever the package's serialisation does).

``ChallengeSubmission.predictions`` maps a scenario id to ``(probabilities (K,), {track_id: (K, 60, 2)})``
with the trajectories in the scenario's city frame, the frame of its parquet positions. Here each
scenario has one scored track, its focal track (single-agent benchmark); a sample's ``sample_token`` and
``map_name`` are the scenario id and its ``instance_token`` the track id, so its batch token
``{track}_{scenario}`` splits at the known scenario id.

* Frame: predzoo predicts in the agent frame of the focal track at the last observed step; the cache
  keeps that pose (``origin``: city x, y and heading, float64), so
  :func:`~predzoo.evaluation.maps.local_to_global` undoes the adapter's
  :class:`~predzoo.data.scene.AgentFrame` exactly, as for the nuScenes submission.
* Modes: the top 6 (the benchmark's K), most likely first, their probabilities clipped at 0 and
  renormalised over those 6 (uniform if they sum to 0), as :mod:`.evaluation` scores them.
  ``from_parquet`` re-ranks rows with pandas' unstable sort by probability, which may swap tied modes;
  :func:`~predzoo.evaluation.metrics.devkit_probabilities` makes them strictly decreasing by a few
  ULPs so the file reads back in predzoo's order.
"""

from __future__ import annotations

import os
import tempfile
from collections.abc import Iterable
from pathlib import Path
from typing import TYPE_CHECKING

import numpy as np
from av2.datasets.motion_forecasting.constants import AV2_SCENARIO_PRED_TIMESTEPS
from av2.datasets.motion_forecasting.eval.submission import ChallengeSubmission
from predzoo_plugins.datasets.av2.adapter import STEP_HZ
from predzoo_plugins.datasets.av2.evaluation import AV2_KS

from predzoo.errors import SubmissionError
from predzoo.evaluation.maps import local_to_global
from predzoo.evaluation.metrics import as_numpy, devkit_probabilities, top_modes
from predzoo.scene_config import SceneConfig

if TYPE_CHECKING:
    from predzoo.data.batch import Batch
    from predzoo.model.types import Prediction

#: the most modes a track may have in the challenge (and the K of its metrics)
MODES = max(AV2_KS)
#: scenario id → (probabilities (K,), {track id: (K, 60, 2) city-frame trajectories})
ScenarioPredictions = dict[str, tuple[np.ndarray, dict[str, np.ndarray]]]


def check_scene(scene: SceneConfig) -> None:
    """The challenge scores 60 future points at 10 Hz; a cache prepared otherwise cannot be submitted."""
    if scene.frequency_hz != STEP_HZ or scene.future_steps != AV2_SCENARIO_PRED_TIMESTEPS:
        raise SubmissionError(
            f"the AV2 challenge takes {AV2_SCENARIO_PRED_TIMESTEPS} future points at {STEP_HZ} Hz; this "
            f"cache has {scene.future_steps} at {scene.frequency_hz:g} Hz (prepare it with AV2's default scene)"
        )


def ranked_probabilities(probs: np.ndarray) -> np.ndarray:
    """(B, k) ranked probabilities clipped at 0 and renormalised per row (uniform where a row sums to 0),
    then strictly decreasing (:func:`devkit_probabilities`) so a sort by probability keeps their order."""
    p = np.clip(np.asarray(probs, np.float64), 0.0, None)
    total = p.sum(axis=1, keepdims=True)
    p = np.where(total > 0, p / np.where(total > 0, total, 1.0), 1.0 / p.shape[1])
    return devkit_probabilities(p)


def challenge_predictions(prediction: Prediction, batch: Batch) -> ScenarioPredictions:
    """One batch as ``ChallengeSubmission.predictions`` entries: the top :data:`MODES` modes of each
    focal track in the city frame, most likely first, with their renormalised probabilities."""
    traj, probs = top_modes(prediction.traj, prediction.probs, MODES)
    if traj.shape[-2] != AV2_SCENARIO_PRED_TIMESTEPS:
        raise SubmissionError(
            f"the model predicts {traj.shape[-2]} future points; the AV2 challenge takes "
            f"{AV2_SCENARIO_PRED_TIMESTEPS} (train it on an AV2 cache of the default scene)"
        )
    glob = local_to_global(traj, as_numpy(batch.origin))
    out: ScenarioPredictions = {}
    for token, scenario_id, modes, p in zip(
        batch.tokens, batch.map_names, glob, ranked_probabilities(probs), strict=True
    ):
        if not token.endswith(f"_{scenario_id}"):
            raise SubmissionError(f"sample {token!r} is not an AV2 focal track of scenario {scenario_id!r}")
        track_id = token[: -len(scenario_id) - 1]
        out[scenario_id] = (np.ascontiguousarray(p), {track_id: np.ascontiguousarray(modes)})
    return out


def write_av2_submission(path: Path, scored: Iterable[tuple[Batch, Prediction]], scene: SceneConfig) -> int:
    """Write ``(batch, prediction)`` pairs as the challenge parquet, atomically; the number of scenarios.

    Built and validated by ``ChallengeSubmission`` (shapes, probabilities that sum to 1), serialised by
    its ``to_parquet``.
    """
    check_scene(scene)
    predictions: ScenarioPredictions = {}
    for batch, pred in scored:
        for scenario_id, entry in challenge_predictions(pred, batch).items():
            if scenario_id in predictions:
                raise SubmissionError(f"scenario {scenario_id} appears twice in the cache")
            predictions[scenario_id] = entry
    submission = ChallengeSubmission(predictions)
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    fd, tmp = tempfile.mkstemp(dir=path.parent, prefix=f".{path.name}.", suffix=".tmp")
    os.close(fd)
    try:
        submission.to_parquet(Path(tmp))
        os.replace(tmp, path)
    except BaseException:
        Path(tmp).unlink(missing_ok=True)
        raise
    return len(predictions)
