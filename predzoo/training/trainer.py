"""The training loop: two stages, validation each epoch, atomic checkpoints, exact resume, optional DDP.

Reproducibility does not rest on global RNG state: the data order comes from a ``DistributedSampler``
seeded by (seed, epoch), flips from (seed, epoch, index), and every forward pass draws its traversals,
latents and K-means seeds from a generator seeded by (seed, epoch, step, rank). A run resumed from the
checkpoint of epoch e therefore continues exactly as the uninterrupted run would have.

Under ``torchrun`` (``WORLD_SIZE`` set) the model is wrapped in ``DistributedDataParallel`` (gloo on
CPU, nccl on CUDA); every rank trains on its shard of each epoch, rank 0 alone validates and writes.
"""

from __future__ import annotations

import dataclasses
import json
import math
import os
import time
from collections.abc import Callable
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import torch
import torch.distributed as dist
from torch import nn
from torch.utils.data import DistributedSampler

from predzoo import __version__
from predzoo.checkpoints import (
    BEST,
    LAST,
    build_model,
    load_checkpoint,
    load_weights,
    run_differences,
    save_atomic,
    with_cache_horizon,
)
from predzoo.data.batch import NODE_YAW, Batch
from predzoo.data.dataset import CacheDataset, make_loader
from predzoo.errors import CheckpointError, PredzooError, TrainingError
from predzoo.files import refuse_links
from predzoo.model.predictor import Predictor
from predzoo.plots import plot_learning_curves
from predzoo.run_config import RunConfig
from predzoo.seeding import on_deterministic_kernels, step_generator
from predzoo.training.priors import fit_training_priors
from predzoo.training.tensorboard import EventLog, open_event_log
from predzoo.zoo import resolve_weights

#: the validation metric that picks the best checkpoint (lower is better)
SELECT_METRIC = "minADE_10"

Event = dict[str, Any]
#: the learning-curve figure of a run folder, redrawn every epoch.
CURVES = "curves.png"
#: one JSON record per epoch (losses, validation metrics, timings), appended as training goes
HISTORY = "log.jsonl"
#: the run config and model description, written before the first epoch: what marks a folder as a run
RUN_JSON = "run.json"
#: the names training writes in a run folder (shell patterns): never through a link
RUN_FILES = (RUN_JSON, HISTORY, CURVES, "best.pt", "last.pt", ".*.tmp", "metrics.json", "metrics.md", "plots")


class _LossStep(nn.Module):
    """Forward = loss terms, so DDP sees plain tensors (it cannot look inside a ``Prediction``)."""

    def __init__(self, model: Predictor) -> None:
        super().__init__()
        self.model = model

    def forward(self, batch: Batch, generator: torch.Generator) -> dict[str, torch.Tensor]:
        return self.model.loss(batch, self.model(batch, generator=generator))


@dataclass
class TrainResult:
    out_dir: Path
    best_epoch: int
    best_metric: float
    history: list[dict[str, Any]] = field(default_factory=list)
    seconds: float = 0.0


def _world() -> tuple[int, int]:
    if dist.is_available() and dist.is_initialized():
        return dist.get_rank(), dist.get_world_size()
    return 0, 1


def init_distributed() -> bool:
    """Join the process group when launched by torchrun; True if distributed."""
    if int(os.environ.get("WORLD_SIZE", "1")) <= 1 or dist.is_initialized():
        return dist.is_initialized()
    backend = "nccl" if torch.cuda.is_available() else "gloo"
    dist.init_process_group(backend=backend)
    return True


@torch.no_grad()
def validate(
    model: Predictor,
    loader: torch.utils.data.DataLoader,
    seed: int,
    device: torch.device,
    frequency_hz: float = 2.0,
) -> dict[str, float]:
    """Mean validation metrics with a fixed generator (the same draw every epoch), kinematics at the
    caches' own frequency."""
    from predzoo.evaluation.evaluate import evaluate_loader

    return evaluate_loader(model, loader, seed=seed, device=device, frequency_hz=frequency_hz)


def check_run_folder(out: Path, run: RunConfig) -> None:
    """Refuse, before anything is written, to train into ``out`` unless it is new, empty, or a run of
    ``run``'s config (its ``run.json``): training overwrites ``run.json`` and ``curves.png`` and appends
    to ``log.jsonl``, so a folder of anything else would be damaged. ``future_steps`` is not compared
    when ``run`` leaves it to the training cache."""
    if not out.exists():
        return
    if not out.is_dir():
        raise PredzooError(f"--out {out} is a file, not a run folder")
    refuse_links(out, RUN_FILES)
    if not any(out.iterdir()):
        return
    try:
        stored = json.loads((out / RUN_JSON).read_text())["run"]
        diff = run_differences(run, stored)
    except (OSError, ValueError, KeyError, TypeError, PredzooError):
        raise PredzooError(
            f"--out {out} is not empty and holds no predzoo run ({RUN_JSON}): training would overwrite"
            " what is there; pick a new or empty folder"
        ) from None
    if not run.future_steps:
        diff = [name for name in diff if name != "future_steps"]
    if diff:
        theirs = RunConfig.from_dict(stored)
        raise PredzooError(
            f"--out {out} belongs to another run ({theirs.encoder}+{theirs.decoder}); differing:"
            f" {', '.join(diff)}; pick another folder"
        )


@on_deterministic_kernels
def train(
    run: RunConfig,
    train_cache: str | Path,
    val_cache: str | Path,
    out_dir: str | Path,
    *,
    resume: bool = False,
    device: str | torch.device = "cpu",
    on_event: Callable[[Event], None] | None = None,
) -> TrainResult:
    """Train ``run`` on ``train_cache``, validate on ``val_cache`` each epoch, write under ``out_dir``.

    ``out_dir`` receives ``last.pt`` (every epoch), ``best.pt`` (lowest validation minADE_10),
    ``log.jsonl``, ``curves.png`` (losses and validation metrics per epoch), ``run.json``, and
    ``tensorboard/`` event files when the ``tensorboard`` package is installed. With ``resume`` a
    matching ``last.pt`` is continued; without it an existing ``last.pt`` is an error, so finished work is
    never overwritten by accident. Nothing is written (not even ``out_dir``) until the caches have
    opened and any checkpoint to resume has been checked. With ``run.patience`` > 0 fine-tuning ends
    early once that many epochs pass without a better validation minADE_10 (a ``stopped`` event; a
    resumed run that had stopped stays stopped). A loss term or validation metric that goes non-finite
    stops training with a :class:`~predzoo.errors.TrainingError`. On the CPU it runs under torch's
    deterministic kernels (:func:`~predzoo.seeding.on_deterministic_kernels`), so a run gives the same
    bits alone or beside other jobs.
    """
    t0 = time.perf_counter()
    emit = on_event or (lambda event: None)
    rank, world = _world()
    device = torch.device(device)
    out = Path(out_dir)
    data = _open_data(run, train_cache, val_cache, rank, world, device)
    run = data.run
    ckpt = _checkpoint_to_resume(out, run, resume)

    model = build_model(run)
    if ckpt is None and run.init_from:  # checked before anything is written
        digest = init_weights(model, run)
        if run.init_digest and digest != run.init_digest:
            raise CheckpointError(
                f"--init-from {run.init_from}: its weights changed since the run began (SHA-256 {digest[:16]}…,"
                f" the run has {run.init_digest[:16]}…)"
            )
    elif ckpt is None and model.decoder.learns_priors:  # a resumed run's priors come with its weights
        fit_training_priors(model.decoder, data.train_set, len(data.loader.dataset), run.seed)
    model = model.to(device)
    optimizer = _optimizer(run, model)
    scheduler = _scheduler(run, optimizer)
    progress = _Progress()
    if ckpt is not None:
        progress = _restore(ckpt, out / LAST, model, optimizer, scheduler)
        emit({"event": "resumed", "epoch": progress.start_epoch})
    if rank == 0:
        out.mkdir(parents=True, exist_ok=True)
        refuse_links(out, RUN_FILES)  # every way into training (run, train, the leaderboard) passes here
        (out / RUN_JSON).write_text(json.dumps({"run": run.to_dict(), "model": model.describe()}, indent=1))

    step_module: nn.Module = _LossStep(model)
    if world > 1:
        step_module = nn.parallel.DistributedDataParallel(step_module, find_unused_parameters=True)
    steps = _Stepper(run, model, step_module, optimizer, scheduler, rank, device, emit)

    events = open_event_log(out, progress.start_epoch) if rank == 0 else None
    emit(
        {
            "event": "start",
            "epochs": run.epochs,
            "steps_per_epoch": len(data.loader),
            "start_epoch": progress.start_epoch,
        }
    )
    for epoch in range(progress.start_epoch, run.epochs):
        if _stop_early(run, epoch - 1, progress.best_epoch, world, device):
            emit({"event": "stopped", "epoch": epoch - 1, "best_epoch": progress.best_epoch})
            break
        record, timing, lr = steps.epoch(epoch, data)
        if rank == 0:
            _close_epoch(run, out, epoch, (record, timing, lr), data, steps, progress, events)
        if world > 1:
            dist.barrier()
        emit({"event": "epoch", **record})
    if events is not None:
        events.close()
    return TrainResult(
        out, progress.best_epoch, progress.best_metric, progress.history, time.perf_counter() - t0
    )


def init_weights(model: Predictor, run: RunConfig) -> str:
    """Load the weights ``run.init_from`` names into ``model`` (priors included), after checking that
    every encoder and decoder tensor has the shape this run's model gives it; returns their SHA-256."""
    ckpt, where, digest = resolve_weights(run.init_from)
    mismatch = f"--init-from {run.init_from}: the weights of {where} do not fit {run.encoder} + {run.decoder}"
    load_weights(model, ckpt["model"], where, mismatch)
    return digest


def check_init_from(run: RunConfig) -> RunConfig:
    """``run`` with the digest of the weights it starts from, once they are found and fit its model:
    checked before any simulation or cache (training checks again, at the training cache's horizon)."""
    if not run.init_from:
        return run
    return dataclasses.replace(run, init_digest=init_weights(build_model(run), run))


@dataclass
class _Data:
    """The run (its horizon set from the training cache) and the loaders it trains and validates on."""

    run: RunConfig
    train_set: CacheDataset
    sampler: DistributedSampler
    loader: torch.utils.data.DataLoader
    val_loader: torch.utils.data.DataLoader


def _open_data(
    run: RunConfig,
    train_cache: str | Path,
    val_cache: str | Path,
    rank: int,
    world: int,
    device: torch.device,
) -> _Data:
    """Open both caches (a corrupt one fails here, before anything is written) and build the loaders."""
    train_set = CacheDataset(train_cache, flip_prob=run.flip_prob, seed=run.seed)
    run = with_cache_horizon(run, train_set.config.future_steps)
    val_set = CacheDataset(val_cache)
    train_idx = range(len(train_set)) if not run.train_limit else range(min(run.train_limit, len(train_set)))
    val_idx = range(len(val_set)) if not run.val_limit else range(min(run.val_limit, len(val_set)))
    train_subset = torch.utils.data.Subset(train_set, list(train_idx))
    val_subset = torch.utils.data.Subset(val_set, list(val_idx))
    if len(train_subset) == 0 or len(val_subset) == 0:
        raise PredzooError(
            f"empty split: {len(train_subset)} training and {len(val_subset)} validation samples"
        )
    sampler = DistributedSampler(train_subset, num_replicas=world, rank=rank, shuffle=True, seed=run.seed)
    # on a GPU, batches are collated into pinned memory so their copies to the device do not block;
    # on the CPU there is nothing to copy
    pin = device.type == "cuda"
    loader = make_loader(
        train_subset, run.batch_size, sampler=sampler, num_workers=run.num_workers, pin_memory=pin
    )
    val_loader = make_loader(val_subset, run.batch_size, num_workers=run.num_workers, pin_memory=pin)
    return _Data(run, train_set, sampler, loader, val_loader)


def _checkpoint_to_resume(out: Path, run: RunConfig, resume: bool) -> dict[str, Any] | None:
    """The ``last.pt`` of ``out`` to continue, None for a fresh run; refuses another run's checkpoint,
    and one that exists without ``resume``, before any work."""
    last = out / LAST
    if not last.exists():
        return None
    if not resume:
        raise PredzooError(f"{out} already holds a run (last.pt); pass --resume to continue it")
    return load_checkpoint(last, run)


@dataclass
class _Progress:
    """Where training stands: the next epoch, the best validation metric so far, the epoch records."""

    start_epoch: int = 0
    best_metric: float = math.inf
    best_epoch: int = -1
    history: list[dict[str, Any]] = field(default_factory=list)


def _restore(
    ckpt: dict[str, Any],
    where: Path,
    model: Predictor,
    optimizer: torch.optim.Optimizer,
    scheduler: torch.optim.lr_scheduler.LRScheduler | None,
) -> _Progress:
    """Load a checkpoint's weights, optimiser and scheduler state, and return its progress; a checkpoint
    that lacks one of them, or holds one of the wrong kind, is one line naming it."""
    load_weights(model, ckpt["model"], where)
    try:
        optimizer.load_state_dict(ckpt["optimizer"])
        for group in optimizer.param_groups:  # a checkpoint's groups carry its (maybe older) setting
            group.update(_OPTIMIZER_IMPLEMENTATION)
        if scheduler is not None and ckpt.get("scheduler"):
            scheduler.load_state_dict(ckpt["scheduler"])
        progress = _Progress(
            int(ckpt["epoch"]) + 1, float(ckpt["best_metric"]), int(ckpt["best_epoch"]), ckpt["history"]
        )
        if not isinstance(progress.history, list):
            raise TypeError(f"history is a {type(progress.history).__name__}, not a list")
    except (KeyError, TypeError, ValueError, AttributeError, RuntimeError) as exc:
        raise CheckpointError(
            f"checkpoint {where} cannot be resumed from: its training state is damaged ({type(exc).__name__}: {exc})"
        ) from exc
    return progress


@dataclass
class _Stepper:
    """Runs the optimisation steps of one epoch on every rank."""

    run: RunConfig
    model: Predictor
    step_module: nn.Module
    optimizer: torch.optim.Optimizer
    scheduler: torch.optim.lr_scheduler.LRScheduler | None
    rank: int
    device: torch.device
    emit: Callable[[Event], None]

    def epoch(self, epoch: int, data: _Data) -> tuple[dict[str, Any], dict[str, float], float]:
        """Train one epoch; its record (stage, mean loss terms), timing and learning rate. A non-finite
        loss term stops training here, naming the epoch, the step and the term."""
        run, model, optimizer = self.run, self.model, self.optimizer
        stage = run.stage_of(epoch)
        model.set_stage(stage)
        model.train()
        data.sampler.set_epoch(epoch)
        data.train_set.set_epoch(epoch)
        sums: dict[str, float] = {}
        seen = 0
        epoch_t0 = time.perf_counter()
        lr = optimizer.param_groups[0]["lr"]  # this epoch's rate (the scheduler steps after it)
        for step, batch in enumerate(data.loader):
            batch = batch.to(self.device)
            losses = self.step_module(batch, step_generator(run.seed, epoch, step, self.rank))
            optimizer.zero_grad(set_to_none=True)
            losses["total"].backward()
            if run.grad_clip > 0:
                nn.utils.clip_grad_norm_(model.parameters(), run.grad_clip)
            optimizer.step()
            values = {name: float(value.detach()) for name, value in losses.items()}
            _check_losses(values, run, epoch, step, stage)
            for name, value in values.items():
                sums[name] = sums.get(name, 0.0) + value * batch.size
            seen += batch.size
            self.emit({"event": "step", "epoch": epoch, "step": step, "stage": stage, **values})
        if self.scheduler is not None:
            self.scheduler.step()
        record: dict[str, Any] = {
            "epoch": epoch,
            "stage": stage,
            **{f"train_{k}": v / seen for k, v in sums.items()},
        }
        return record, {"train_seconds": time.perf_counter() - epoch_t0}, lr


def _check_losses(values: dict[str, float], run: RunConfig, epoch: int, step: int, stage: str) -> None:
    for name, value in values.items():
        if not math.isfinite(value):
            raise TrainingError(
                f"training went non-finite at epoch {epoch}, step {step} ({stage}): loss term '{name}'"
                f" of decoder '{run.decoder}' is {value}; nothing of this epoch was saved"
            )


def _close_epoch(
    run: RunConfig,
    out: Path,
    epoch: int,
    trained: tuple[dict[str, Any], dict[str, float], float],
    data: _Data,
    steps: _Stepper,
    progress: _Progress,
    events: EventLog | None,
) -> None:
    """Rank 0's end of an epoch: validate, keep the best, write the checkpoints, the log and the curves."""
    record, timing, lr = trained
    model = steps.model
    val_t0 = time.perf_counter()
    metrics = validate(model, data.val_loader, run.seed, steps.device, data.train_set.config.frequency_hz)
    timing["val_seconds"] = time.perf_counter() - val_t0
    bad = next((name for name, value in metrics.items() if not math.isfinite(value)), None)
    if bad is not None:
        raise TrainingError(
            f"validation after epoch {epoch} gave {bad} = {metrics[bad]}: decoder '{run.decoder}' predicts"
            " non-finite coordinates; nothing of this epoch was saved"
        )
    record.update({f"val_{k}": v for k, v in metrics.items()})
    record["lr"] = lr
    improved = metrics[SELECT_METRIC] < progress.best_metric
    if improved:
        progress.best_metric, progress.best_epoch = metrics[SELECT_METRIC], epoch
    progress.history.append(record)
    ckpt = {
        "model": model.state_dict(),
        "optimizer": steps.optimizer.state_dict(),
        "scheduler": steps.scheduler.state_dict() if steps.scheduler is not None else None,
        "epoch": epoch,
        "best_metric": progress.best_metric,
        "best_epoch": progress.best_epoch,
        "history": progress.history,
        "run": run.to_dict(),
        "model_description": model.describe(),
        "predzoo_version": __version__,
        "node_yaw": NODE_YAW,
    }
    if improved:
        save_atomic(ckpt, out / BEST)
    save_atomic(ckpt, out / LAST)  # last, so that a kill between the two never loses the best
    # finished_at (the wall clock) dates a killed run's last epoch; the events need no such field
    with open(out / HISTORY, "a") as log:
        log.write(json.dumps({**record, **timing, "finished_at": time.time()}) + "\n")
    plot_learning_curves(
        progress.history, out / CURVES, title=f"{run.encoder} + {run.decoder}, seed {run.seed}"
    )
    if events is not None:
        events.epoch({**record, **timing})


def _stop_early(run: RunConfig, last_epoch: int, best_epoch: int, world: int, device: torch.device) -> bool:
    """Early stopping, decided on rank 0 (the only one that validates) and shared with the others.

    Checked before each epoch, from the checkpoint's own counters, so a resumed run that had stopped
    stays stopped."""
    if run.patience <= 0:  # the same on every rank: no collective needed
        return False
    stop = run.patience_exhausted(last_epoch, best_epoch)
    if world > 1:
        flag = torch.tensor([float(stop)], device=device)
        dist.broadcast(flag, src=0)
        stop = bool(flag.item())
    return stop


#: Adam (or AdamW) over all parameters at once: on the CPU, where torch's default is a loop over the
#: parameters, this is the same bits at ~60 % of the time (``fused`` is faster still but rounds
#: differently, so runs would no longer match earlier ones)
_OPTIMIZER_IMPLEMENTATION = {"foreach": True}


def _optimizer(run: RunConfig, model: nn.Module) -> torch.optim.Optimizer:
    params, impl = model.parameters(), _OPTIMIZER_IMPLEMENTATION
    if run.optimizer == "adamw_step":
        return torch.optim.AdamW(params, lr=run.lr, weight_decay=run.weight_decay or 1e-2, **impl)
    return torch.optim.Adam(params, lr=run.lr, weight_decay=run.weight_decay, **impl)


def _scheduler(
    run: RunConfig, optimizer: torch.optim.Optimizer
) -> torch.optim.lr_scheduler.LRScheduler | None:
    if run.lr_schedule == "cosine":
        return torch.optim.lr_scheduler.CosineAnnealingLR(
            optimizer, T_max=max(run.epochs, 1), eta_min=run.lr * run.lr_min_ratio
        )
    if run.step_epochs <= 0:
        return None
    return torch.optim.lr_scheduler.StepLR(optimizer, step_size=run.step_epochs, gamma=run.lr_gamma)
