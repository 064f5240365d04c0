"""Checkpoints: the one place that writes, reads and rebuilds a run's model, for training and evaluation.

A checkpoint is a dict saved with ``torch.save``: the model's and optimiser's state, the epoch, the best
validation metric so far, the history, and the run's :class:`~predzoo.run_config.RunConfig` as a
dict, from which :func:`build_model` rebuilds the same architecture (through the registry) before the
weights are loaded.

It holds tensors and plain data only (numbers, strings, lists, tuples, dicts), and it is read with
``torch.load(weights_only=True)``, which refuses anything else: checkpoints are shared between people,
and unpickling a Python object runs whatever code its file names. A file that needs more is one line,
never unpickled; :func:`convert_checkpoint` (``predzoo checkpoint convert``) rewrites a trusted one once.
"""

from __future__ import annotations

import dataclasses
import enum
import os
import pickle
import re
import warnings
from collections import OrderedDict
from collections.abc import Mapping
from pathlib import Path
from typing import Any

import numpy as np
import torch
from torch import nn

from predzoo.data.batch import NODE_YAW
from predzoo.errors import CheckpointError, PredzooError, storage_error
from predzoo.model.predictor import Predictor
from predzoo.model.sampling_decoder import SamplingConfig
from predzoo.registry import build_predictor, get_decoder_cls, load_presets
from predzoo.run_config import RunConfig

#: file names inside a run folder: every epoch, and the best on the validation metric.
LAST, BEST = "last.pt", "best.pt"


#: the command that rewrites a checkpoint of Python objects as plain data (``predzoo checkpoint convert``)
CONVERT_COMMAND = "predzoo checkpoint convert {path} --out NEW.pt --trust-pickle"
#: what checkpoints of an older predzoo pickled (its configs, numpy scalars): only these get the convert hint
OLD_PICKLED = ("predzoo.", "numpy.", "collections.OrderedDict", "torch.")
#: values ``torch.load(weights_only=True)`` reads back as they were written
_PLAIN_TYPES = (bool, int, float, complex, str, bytes, type(None))


def plain_data(value: Any, where: str = "checkpoint") -> Any:
    """``value`` as tensors and plain data, which ``weights_only`` loading accepts: dataclasses become
    dicts, numpy scalars and arrays numbers and tensors, enums their values, paths strings.

    Containers that need no change are returned as they are (a state dict keeps its ``_metadata``).
    Anything else is a :class:`~predzoo.errors.CheckpointError` naming where it sits.
    """
    if isinstance(value, torch.Tensor) or type(value) in _PLAIN_TYPES or isinstance(value, torch.Size):
        return value
    if isinstance(value, np.generic):
        return plain_data(value.item(), where)
    if isinstance(value, np.ndarray):
        return torch.from_numpy(np.ascontiguousarray(value))
    if isinstance(value, enum.Enum):
        return plain_data(value.value, where)
    if isinstance(value, os.PathLike):
        return os.fspath(value)
    if dataclasses.is_dataclass(value) and not isinstance(value, type):
        fields = dataclasses.fields(value)
        return {f.name: plain_data(getattr(value, f.name), f"{where}.{f.name}") for f in fields}
    if isinstance(value, Mapping):
        pairs = [(plain_data(k, where), plain_data(v, f"{where}[{k!r}]")) for k, v in value.items()]
        if type(value) in (dict, OrderedDict) and all(
            k2 is k and v2 is v for (k2, v2), (k, v) in zip(pairs, value.items(), strict=True)
        ):
            return value
        if not isinstance(value, OrderedDict):
            return dict(pairs)
        out = OrderedDict(pairs)
        if hasattr(value, "_metadata"):  # a state dict's module versions
            out._metadata = value._metadata  # type: ignore[attr-defined]
        return out
    if isinstance(value, (list, tuple, set)):
        items = [plain_data(item, f"{where}[{i}]") for i, item in enumerate(value)]
        if type(value) in (list, tuple, set) and all(a is b for a, b in zip(items, value, strict=True)):
            return value
        kind = set if isinstance(value, set) else list if isinstance(value, list) else tuple
        return kind(items)
    raise CheckpointError(
        f"{where} holds a {type(value).__qualname__}, which a checkpoint cannot store (tensors and plain data only)"
    )


def save_atomic(obj: Any, path: Path) -> None:
    """``torch.save`` of ``obj`` as plain data to a temporary name, then rename: a killed run never leaves
    half a checkpoint, and a failed write (a full disk) leaves no temporary behind and says where."""
    plain = plain_data(obj)
    tmp = path.with_name(f".{path.name}.tmp")
    tmp.unlink(missing_ok=True)  # a leftover or a planted link: torch.save would write through a link
    try:
        torch.save(plain, tmp)
        os.replace(tmp, path)
    except (OSError, RuntimeError) as exc:  # torch's zip writer turns a failed write into RuntimeError
        tmp.unlink(missing_ok=True)
        raise storage_error(path, exc, "checkpoint") from exc
    except BaseException:
        tmp.unlink(missing_ok=True)
        raise


def read_plain(path: Path) -> Any:
    """What ``path`` holds, read with ``weights_only=True``: a file that is not tensors and plain data,
    or not a torch file at all, is a one-line :class:`~predzoo.errors.CheckpointError`."""
    try:
        with warnings.catch_warnings():  # a plain pickle file makes torch warn about its protocol first
            warnings.filterwarnings("ignore", message="Detected pickle protocol")
            return torch.load(path, map_location="cpu", weights_only=True)
    except pickle.UnpicklingError as exc:
        found = re.search(r"GLOBAL ([\w.]+)", str(exc))
        if found is None:
            raise CheckpointError(
                f"checkpoint {path} cannot be read (not a torch file of tensors and plain data: {_reason(exc)})"
            ) from exc
        name = found.group(1)
        hint = (
            f"; if you trust where it came from: {CONVERT_COMMAND.format(path=path)}"
            if name.startswith(OLD_PICKLED)
            else "; an older predzoo never pickled that: do not convert it"
        )
        raise CheckpointError(
            f"checkpoint {path} holds the Python object {name}, not only tensors and plain data,"
            f" so it is not loaded (that would run code it names){hint}"
        ) from exc
    except Exception as exc:  # torch raises several types for a damaged file
        raise CheckpointError(
            f"checkpoint {path} cannot be read ({exc.__class__.__name__}: {_reason(exc)})"
        ) from exc


#: the lines of torch's loading errors that explain torch's defaults rather than this file
_BOILERPLATE = ("Weights only load failed", "Please file an issue", "Check the documentation")


def _reason(exc: BaseException) -> str:
    """The line of a torch error that says what is wrong with the file."""
    lines = [line.strip() for line in str(exc).splitlines() if line.strip()]
    useful = [line for line in lines if not line.startswith(_BOILERPLATE)]
    return (useful or lines or [type(exc).__name__])[0]


def load_checkpoint(path: str | Path, run: RunConfig | None = None) -> dict[str, Any]:
    """Load a checkpoint, refusing one written for another model or run config."""
    path = Path(path)
    if not path.is_file():
        raise CheckpointError(f"no checkpoint at {path}")
    ckpt = read_plain(path)
    if (
        not isinstance(ckpt, dict)
        or not isinstance(ckpt.get("model"), Mapping)
        or not isinstance(ckpt.get("run"), dict)
    ):
        raise CheckpointError(f"{path} is not a predzoo checkpoint")
    check_node_yaw(ckpt, path)
    if run is not None and ckpt["run"] != run.to_dict():
        try:
            theirs = RunConfig.from_dict(ckpt["run"])
            diff = run_differences(run, ckpt["run"])
        except (KeyError, TypeError, ValueError, AttributeError) as exc:
            raise CheckpointError(f"checkpoint {path} holds a damaged run config ({exc})") from exc
        if diff:
            raise CheckpointError(
                f"checkpoint {path} belongs to another run ({theirs.encoder}+{theirs.decoder}); differing: {', '.join(diff)}"
            )
    return ckpt


def run_differences(run: RunConfig, stored: dict[str, Any]) -> list[str]:
    """The fields in which the stored run config ``stored`` differs from ``run`` (not ``num_workers``,
    which changes no result). Read through ``from_dict``, so a field added since counts at its default."""
    theirs = RunConfig.from_dict(stored).to_dict()
    return [k for k, v in run.to_dict().items() if theirs.get(k) != v and k != "num_workers"]


def convert_checkpoint(old: str | Path, new: str | Path) -> dict[str, Any]:
    """Rewrite the checkpoint ``old`` (one that pickled Python objects: a run config as a dataclass,
    numpy scalars) as tensors and plain data in ``new``, and return it as it now loads.

    Unpickling ``old`` runs whatever code it names: only for a file from a source you trust.
    """
    old, new = Path(old), Path(new)
    if not old.is_file():
        raise CheckpointError(f"no checkpoint at {old}")
    try:
        ckpt = torch.load(old, map_location="cpu", weights_only=False)
    except Exception as exc:
        raise CheckpointError(
            f"checkpoint {old} cannot be read ({exc.__class__.__name__}: {_reason(exc)})"
        ) from exc
    if not isinstance(ckpt, dict) or "model" not in ckpt or "run" not in ckpt:
        raise CheckpointError(f"{old} is not a predzoo checkpoint")
    plain = plain_data(ckpt)
    RunConfig.from_dict(plain["run"])  # a run config this predzoo can rebuild, before anything is written
    save_atomic(plain, new)
    return load_checkpoint(new)


def weight_differences(model: nn.Module, state: Mapping[str, Any]) -> list[str]:
    """How the weights ``state`` differ from what ``model`` holds, in words: missing and unexpected
    keys (the first of each), and the first shape that differs; empty when they fit."""
    own = model.state_dict()
    missing = [k for k in own if k not in state]
    unexpected = [k for k in state if k not in own]
    shapes = [
        f"{k} is {tuple(state[k].shape)} there, {tuple(own[k].shape)} here"
        for k in own
        if k in state and isinstance(state[k], torch.Tensor) and state[k].shape != own[k].shape
    ]
    parts = []
    if missing:
        parts.append(f"{len(missing)} missing (first {missing[0]})")
    if unexpected:
        parts.append(f"{len(unexpected)} unexpected (first {unexpected[0]})")
    if shapes:
        parts.append(f"shape of {shapes[0]}")
    return parts


def load_weights(
    model: nn.Module, state: Mapping[str, Any], where: str | Path, mismatch: str | None = None
) -> None:
    """``model.load_state_dict(state)``, with a one-line error naming ``where`` and what differs when the
    weights belong to another model (missing or unexpected keys, or the first shape that differs).

    :param mismatch: what that error says before the differences (default: that the weights in ``where``
        belong to another model than its run config builds).
    """
    parts = weight_differences(model, state)
    if parts:
        head = mismatch or f"the weights in {where} belong to another model than its run config builds"
        raise CheckpointError(f"{head}: {'; '.join(parts)}")
    try:
        model.load_state_dict(state)
    except RuntimeError as exc:  # a value load_state_dict refuses after all (a non-tensor entry)
        raise CheckpointError(f"the weights in {where} cannot be loaded: {_reason(exc)}") from exc


def check_node_yaw(ckpt: dict[str, Any], path: Path) -> None:
    """Refuse a checkpoint trained on another lane-yaw convention than :func:`~predzoo.data.batch.collate`
    gives; warn on one that predates the marker (a predzoo that wrote none may have fed lane yaw in the
    agent frame, π/2 ahead, so its predictions here would be off)."""
    theirs = ckpt.get("node_yaw")
    if theirs is None:
        warnings.warn(
            f"checkpoint {path} records no lane-yaw convention: if an older predzoo trained it,"
            f" its encoder may have read lane yaw in the agent frame, while this predzoo feeds it relative to the"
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
    path = Path(run_dir) / which
    ckpt = load_checkpoint(path)
    try:
        run = RunConfig.from_dict(ckpt["run"])
    except (KeyError, TypeError, ValueError, AttributeError) as exc:
        raise CheckpointError(f"checkpoint {path} holds a damaged run config ({exc})") from exc
    if decoder_options:
        run = dataclasses.replace(run, decoder_options={**run.decoder_options, **decoder_options})
    try:
        model = build_model(run)
    except PredzooError:
        raise
    except (KeyError, TypeError, ValueError, AttributeError, RuntimeError) as exc:
        raise CheckpointError(
            f"checkpoint {path} holds a run config this predzoo cannot build"
            f" ({type(exc).__name__}: {_reason(exc)})"
        ) from exc
    load_weights(model, ckpt["model"], path)
    return model, ckpt
