"""Checkpoints: the one place that writes, reads and rebuilds a run's model, for training and evaluation.

A checkpoint is a dict saved with ``torch.save``: the model's and optimiser's state, the epoch, the best
validation metric so far, the history, and the run's :class:`~predzoo.run_config.RunConfig` as a
dict, from which :func:`build_model` rebuilds the same architecture (through the registry) before the
weights are loaded.
"""

from __future__ import annotations

import dataclasses
import os
import warnings
from pathlib import Path
from typing import Any

import torch

from predzoo.data.batch import NODE_YAW
from predzoo.errors import PredzooError
from predzoo.model.predictor import Predictor
from predzoo.model.sampling_decoder import SamplingConfig
from predzoo.registry import build_predictor, get_decoder_cls, load_presets
from predzoo.run_config import RunConfig

#: file names inside a run folder: every epoch, and the best on the validation metric.
LAST, BEST = "last.pt", "best.pt"


def save_atomic(obj: Any, path: Path) -> None:
    """``torch.save`` to a temporary name, then rename: a killed run never leaves half a checkpoint."""
    tmp = path.with_name(f".{path.name}.tmp")
    torch.save(obj, tmp)
    os.replace(tmp, path)


def load_checkpoint(path: str | Path, run: RunConfig | None = None) -> dict[str, Any]:
    """Load a checkpoint, refusing one written for another model or run config."""
    path = Path(path)
    if not path.is_file():
        raise PredzooError(f"no checkpoint at {path}")
    try:
        ckpt = torch.load(path, map_location="cpu", weights_only=False)
    except Exception as exc:  # torch raises several types for a damaged file
        raise PredzooError(f"checkpoint {path} cannot be read ({exc.__class__.__name__}: {exc})") from exc
    if not isinstance(ckpt, dict) or "model" not in ckpt or "run" not in ckpt:
        raise PredzooError(f"{path} is not a predzoo checkpoint")
    check_node_yaw(ckpt, path)
    if run is not None and ckpt["run"] != run.to_dict():
        # through from_dict, so a field added since the checkpoint was written counts at its default
        theirs = RunConfig.from_dict(ckpt["run"])
        stored = theirs.to_dict()
        diff = [k for k, v in run.to_dict().items() if stored.get(k) != v and k != "num_workers"]
        if diff:
            raise PredzooError(
                f"checkpoint {path} belongs to another run ({theirs.encoder}+{theirs.decoder}); differing: {', '.join(diff)}"
            )
    return ckpt


def check_node_yaw(ckpt: dict[str, Any], path: Path) -> None:
    """Refuse a checkpoint trained on another lane-yaw convention than :func:`~predzoo.data.batch.collate`
    gives; warn on one that predates the marker (written before 17 December 2026: such a model read lane
    yaw in the agent frame, π/2 ahead, and its predictions here would be off unless it was trained by
    the code that introduced the relative yaw)."""
    theirs = ckpt.get("node_yaw")
    if theirs is None:
        warnings.warn(
            f"checkpoint {path} records no lane-yaw convention: if it was trained before 17 December 2026"
            f" its encoder read lane yaw in the agent frame, while this predzoo feeds it relative to the"
            f" target's heading ({NODE_YAW!r}); retrain it, or add node_yaw={NODE_YAW!r} to it if it was"
            " trained on the relative yaw",
            stacklevel=3,
        )
    elif theirs != NODE_YAW:
        raise PredzooError(
            f"checkpoint {path} was trained on lane yaw {theirs!r}, this predzoo feeds {NODE_YAW!r}: retrain it"
        )


#: the decoders' default output length (6 s at 2 Hz); a run stores ``future_steps`` only when it differs,
#: so nuScenes runs and their checkpoints keep the run config they had.
DEFAULT_FUTURE_STEPS = SamplingConfig.future_steps


def with_cache_horizon(run: RunConfig, cache_future_steps: int) -> RunConfig:
    """``run`` with ``future_steps`` set from the training cache's scene config where it is unset."""
    if run.future_steps or cache_future_steps == DEFAULT_FUTURE_STEPS:
        return run
    return dataclasses.replace(run, future_steps=cache_future_steps)


def build_model(run: RunConfig) -> Predictor:
    """The run's model, its parameters initialised from the run's seed."""
    options = dict(run.decoder_options)
    counts = {
        "train_samples": run.train_samples,
        "eval_samples": run.eval_samples,
        "future_steps": run.future_steps,
    }
    if any(counts.values()):
        presets = load_presets()
        plugin = presets.decoder(run.decoder).plugin if run.decoder in presets.decoders else run.decoder
        fields = {f.name for f in dataclasses.fields(get_decoder_cls(plugin).Config)}
        if run.future_steps and "future_steps" not in fields:
            raise PredzooError(
                f"decoder '{plugin}' has no future_steps option: it cannot predict this dataset's "
                f"{run.future_steps} future points"
            )
        for name, value in counts.items():
            if value and name in fields:
                options.setdefault(name, value)
    torch.manual_seed(run.seed)
    return build_predictor(run.encoder, run.decoder, **options)


def load_model(
    run_dir: str | Path, which: str = BEST, decoder_options: dict[str, Any] | None = None
) -> tuple[Predictor, dict[str, Any]]:
    """The model of a run folder with the weights of ``best.pt`` (or ``last.pt``), and its checkpoint.

    :param decoder_options: decoder config fields to set on top of the run's own (checked like the run's;
        for inference-time options such as ``lane_filter_dist``). The returned checkpoint is unchanged.
    """
    ckpt = load_checkpoint(Path(run_dir) / which)
    run = RunConfig.from_dict(ckpt["run"])
    if decoder_options:
        run = dataclasses.replace(run, decoder_options={**run.decoder_options, **decoder_options})
    model = build_model(run)
    model.load_state_dict(ckpt["model"])
    return model, ckpt
