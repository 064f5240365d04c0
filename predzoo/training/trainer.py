"""The training loop: two stages, validation each epoch, atomic checkpoints, exact resume, optional DDP.

Reproducibility does not rest on global RNG state: the data order comes from a ``DistributedSampler``
seeded by (seed, epoch), flips from (seed, epoch, index), and every forward pass draws its traversals,
latents and K-means seeds from a generator seeded by (seed, epoch, step, rank). A run resumed from the
checkpoint of epoch e therefore continues exactly as the uninterrupted run would have.

Under ``torchrun`` (``WORLD_SIZE`` set) the model is wrapped in ``DistributedDataParallel`` (gloo on
CPU, nccl on CUDA); every rank trains on its shard of each epoch, rank 0 alone validates and writes.
"""

from __future__ import annotations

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
from predzoo.checkpoints import BEST, LAST, build_model, load_checkpoint, save_atomic, with_cache_horizon
from predzoo.data.batch import NODE_YAW, Batch
from predzoo.data.dataset import CacheDataset, make_loader
from predzoo.errors import PredzooError
from predzoo.model.predictor import Predictor
from predzoo.plots import plot_learning_curves
from predzoo.run_config import RunConfig
from predzoo.seeding import on_deterministic_kernels, step_generator
from predzoo.training.tensorboard import open_event_log

#: the validation metric that picks the best checkpoint (lower is better)
SELECT_METRIC = "minADE_10"

Event = dict[str, Any]
#: the learning-curve figure of a run folder, redrawn every epoch.
CURVES = "curves.png"
#: one JSON record per epoch (losses, validation metrics, timings), appended as training goes
HISTORY = "log.jsonl"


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
    model: Predictor, loader: torch.utils.data.DataLoader, seed: int, device: torch.device
) -> dict[str, float]:
    """Mean validation metrics with a fixed generator (the same draw every epoch)."""
    from predzoo.evaluation.evaluate import evaluate_loader

    return evaluate_loader(model, loader, seed=seed, device=device)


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
    never overwritten by accident. With ``run.patience`` > 0 fine-tuning ends early once that many
    epochs pass without a better validation minADE_10 (a ``stopped`` event; a resumed run that had
    stopped stays stopped). On the CPU it runs under torch's deterministic kernels
    (:func:`~predzoo.seeding.on_deterministic_kernels`), so a run gives the same bits alone or beside
    other jobs.
    """
    t0 = time.perf_counter()
    emit = on_event or (lambda event: None)
    rank, world = _world()
    device = torch.device(device)
    out = Path(out_dir)
    if rank == 0:
        out.mkdir(parents=True, exist_ok=True)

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

    last = out / LAST
    ckpt = None
    if last.exists():
        if not resume:
            raise PredzooError(f"{out} already holds a run (last.pt); pass --resume to continue it")
        ckpt = load_checkpoint(last, run)  # refuses another run's checkpoint before any work

    model = build_model(run).to(device)
    optimizer = _optimizer(run, model)
    scheduler = _scheduler(run, optimizer)
    start_epoch, best_metric, best_epoch, history = 0, math.inf, -1, []
    if ckpt is not None:
        model.load_state_dict(ckpt["model"])
        optimizer.load_state_dict(ckpt["optimizer"])
        for group in optimizer.param_groups:  # a checkpoint's groups carry its (maybe older) setting
            group.update(_OPTIMIZER_IMPLEMENTATION)
        if scheduler is not None and ckpt.get("scheduler"):
            scheduler.load_state_dict(ckpt["scheduler"])
        start_epoch, best_metric, best_epoch = ckpt["epoch"] + 1, ckpt["best_metric"], ckpt["best_epoch"]
        history = ckpt["history"]
        emit({"event": "resumed", "epoch": start_epoch})
    if rank == 0:
        (out / "run.json").write_text(json.dumps({"run": run.to_dict(), "model": model.describe()}, indent=1))

    step_module: nn.Module = _LossStep(model)
    if world > 1:
        step_module = nn.parallel.DistributedDataParallel(step_module, find_unused_parameters=True)

    events = open_event_log(out, start_epoch) if rank == 0 else None
    emit({"event": "start", "epochs": run.epochs, "steps_per_epoch": len(loader), "start_epoch": start_epoch})
    for epoch in range(start_epoch, run.epochs):
        if _stop_early(run, epoch - 1, best_epoch, world, device):
            emit({"event": "stopped", "epoch": epoch - 1, "best_epoch": best_epoch})
            break
        stage = run.stage_of(epoch)
        model.set_stage(stage)
        model.train()
        sampler.set_epoch(epoch)
        train_set.set_epoch(epoch)
        sums: dict[str, float] = {}
        seen = 0
        epoch_t0 = time.perf_counter()
        lr = optimizer.param_groups[0]["lr"]  # this epoch's rate (the scheduler steps after it)
        for step, batch in enumerate(loader):
            batch = batch.to(device)
            losses = step_module(batch, step_generator(run.seed, epoch, step, rank))
            optimizer.zero_grad(set_to_none=True)
            losses["total"].backward()
            if run.grad_clip > 0:
                nn.utils.clip_grad_norm_(model.parameters(), run.grad_clip)
            optimizer.step()
            for name, value in losses.items():
                sums[name] = sums.get(name, 0.0) + float(value.detach()) * batch.size
            seen += batch.size
            emit(
                {
                    "event": "step",
                    "epoch": epoch,
                    "step": step,
                    "stage": stage,
                    **{k: float(v.detach()) for k, v in losses.items()},
                }
            )
        if scheduler is not None:
            scheduler.step()
        record: dict[str, Any] = {
            "epoch": epoch,
            "stage": stage,
            **{f"train_{k}": v / seen for k, v in sums.items()},
        }
        timing = {"train_seconds": time.perf_counter() - epoch_t0}
        if rank == 0:
            val_t0 = time.perf_counter()
            metrics = validate(model, val_loader, run.seed, device)
            timing["val_seconds"] = time.perf_counter() - val_t0
            record.update({f"val_{k}": v for k, v in metrics.items()})
            improved = metrics[SELECT_METRIC] < best_metric
            if improved:
                best_metric, best_epoch = metrics[SELECT_METRIC], epoch
            record["lr"] = lr
            history.append(record)
            ckpt = {
                "model": model.state_dict(),
                "optimizer": optimizer.state_dict(),
                "scheduler": scheduler.state_dict() if scheduler is not None else None,
                "epoch": epoch,
                "best_metric": best_metric,
                "best_epoch": best_epoch,
                "history": history,
                "run": run.to_dict(),
                "model_description": model.describe(),
                "predzoo_version": __version__,
                "node_yaw": NODE_YAW,
            }
            if improved:
                save_atomic(ckpt, out / BEST)
            save_atomic(ckpt, last)  # last, so that a kill between the two never loses the best
            # finished_at (the wall clock) dates a killed run's last epoch; the events need no such field
            with open(out / HISTORY, "a") as log:
                log.write(json.dumps({**record, **timing, "finished_at": time.time()}) + "\n")
            plot_learning_curves(
                history, out / CURVES, title=f"{run.encoder} + {run.decoder}, seed {run.seed}"
            )
            if events is not None:
                events.epoch({**record, **timing})
        if world > 1:
            dist.barrier()
        emit({"event": "epoch", **record})
    if events is not None:
        events.close()
    return TrainResult(out, best_epoch, best_metric, history, time.perf_counter() - t0)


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
#: parameters, this is the same bits at ~60 % of the time (issue 10; ``fused`` is faster still but rounds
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
