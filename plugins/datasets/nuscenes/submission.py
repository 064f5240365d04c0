"""The nuScenes prediction challenge's submission JSON: write it from predictions, read it back.

A submission is a JSON list of ``nuscenes.eval.prediction.data_classes.Prediction(...).serialize()``
records, one per ``instance_sample`` target: ``{"instance", "sample", "prediction": (K, 12, 2) in the
GLOBAL frame, "probabilities": (K,)}``. That is what ``nuscenes.eval.prediction.compute_metrics``
scores and what the challenge server accepts (at most 25 modes per target). predzoo predicts in the
agent frame; :func:`~predzoo.evaluation.maps.local_to_global` converts with the devkit's
``convert_local_coords_to_global`` rotation, the exact inverse of the adapter's frame.

Modes are written most likely first, in predzoo's ranking (:func:`~predzoo.evaluation.metrics.rank_modes`:
by probability, ties in the order the decoder gives). The devkit re-ranks them with
``np.flip(np.argsort(probs))``, which would reverse or scramble tied modes, so the probabilities are
written strictly decreasing (:func:`~predzoo.evaluation.metrics.devkit_probabilities`): a tied probability is raised by the fewest
float64 ULPs that make it larger than the next one (at most K ULPs, ~1e-16 for p ~ 0.1), and every
untied value is written unchanged. No epsilon to choose, no metric changes, and the devkit ranks the
modes exactly as predzoo does. Coordinates and probabilities are written as float64, and Python's JSON
writes floats exactly, so reading a file back gives the written arrays bit for bit.
"""

from __future__ import annotations

import json
import os
import tempfile
from collections.abc import Iterable
from pathlib import Path
from typing import TYPE_CHECKING, Any

import numpy as np
from nuscenes.eval.prediction.data_classes import MAX_NUMBER_OF_MODES
from nuscenes.eval.prediction.data_classes import Prediction as DevkitPrediction

from predzoo.data.adapter import SubmissionFormat
from predzoo.errors import SubmissionError
from predzoo.evaluation.maps import global_to_local, local_to_global
from predzoo.evaluation.metrics import as_numpy, devkit_probabilities, top_modes
from predzoo.scene_config import SceneConfig

if TYPE_CHECKING:
    from predzoo.data.batch import Batch
    from predzoo.model.types import Prediction


def to_devkit(
    prediction: Prediction, batch: Batch, max_modes: int = MAX_NUMBER_OF_MODES
) -> list[DevkitPrediction]:
    """One devkit ``Prediction`` per sample of ``batch``: global-frame modes, most likely first, with
    strictly decreasing probabilities (:func:`~predzoo.evaluation.metrics.devkit_probabilities`) so the devkit keeps that order.

    :param max_modes: keep at most this many modes, the most likely (the challenge accepts 25).
    """
    if max_modes > MAX_NUMBER_OF_MODES:
        raise ValueError(f"the challenge accepts at most {MAX_NUMBER_OF_MODES} modes, not {max_modes}")
    traj, probs = top_modes(prediction.traj, prediction.probs, max_modes)
    probs = devkit_probabilities(probs)
    glob = local_to_global(traj, as_numpy(batch.origin))
    out = []
    for token, modes, p in zip(batch.tokens, glob, probs, strict=True):
        instance, _, sample = token.partition("_")
        out.append(DevkitPrediction(instance, sample, np.ascontiguousarray(modes), np.ascontiguousarray(p)))
    return out


def submission_records(prediction: Prediction, batch: Batch) -> list[dict[str, Any]]:
    """The serialised submission records of one batch (``DevkitPrediction.serialize()``)."""
    return [p.serialize() for p in to_devkit(prediction, batch)]


def write_submission(path: str | Path, records: Iterable[dict[str, Any]]) -> Path:
    """Write records as the submission JSON, atomically (a partial file never appears under ``path``)."""
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    records = list(records)
    tokens = [f"{r['instance']}_{r['sample']}" for r in records]
    if len(set(tokens)) != len(tokens):
        dup = next(t for t in tokens if tokens.count(t) > 1)
        raise ValueError(f"submission lists target {dup} more than once")
    fd, tmp = tempfile.mkstemp(dir=path.parent, prefix=f".{path.name}.", suffix=".tmp")
    try:
        with os.fdopen(fd, "w") as f:
            json.dump(records, f, allow_nan=False)
        os.replace(tmp, path)
    except ValueError as exc:  # allow_nan=False: the model predicted a non-finite coordinate
        Path(tmp).unlink(missing_ok=True)
        raise SubmissionError(
            f"{path}: a prediction is not finite (NaN or infinity), which no challenge file may hold; nothing written"
        ) from exc
    except BaseException:
        Path(tmp).unlink(missing_ok=True)
        raise
    return path


def write_nuscenes_submission(
    path: Path, scored: Iterable[tuple[Batch, Prediction]], scene: SceneConfig
) -> int:
    """The nuScenes submission JSON of ``(batch, prediction)`` pairs (the :data:`SubmissionFormat` writer);
    the number of records written."""
    records = [r for batch, pred in scored for r in submission_records(pred, batch)]
    write_submission(path, records)
    return len(records)


#: ``predzoo submit``'s default: the nuScenes prediction challenge's JSON
NUSCENES_SUBMISSION = SubmissionFormat(
    ".json", "the nuScenes prediction challenge's submission JSON", write_nuscenes_submission
)


def read_submission(path: str | Path) -> list[DevkitPrediction]:
    """The records of a submission file, validated by the devkit's ``Prediction.deserialize``."""
    with open(path) as f:
        records = json.load(f)
    if not isinstance(records, list):
        raise ValueError(f"{path}: a submission is a JSON list of prediction records")
    return [DevkitPrediction.deserialize(r) for r in records]


def to_agent_frame(predictions: list[DevkitPrediction], origin: np.ndarray) -> np.ndarray:
    """(B, K, F, 2) agent-frame modes of equally sized devkit predictions; ``origin`` (B, 3)."""
    glob = np.stack([p.prediction for p in predictions])
    return global_to_local(glob, origin)
