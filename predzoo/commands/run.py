"""``predzoo run`` and ``predzoo train``: train and evaluate one encoder × decoder combination.

``run`` is the whole job: SUMO-town (unless ``--dataroot``), caches, training, evaluation on the test
split against a constant-velocity baseline, ``metrics.json``/``metrics.md``, plots, and the table.
``train`` only trains on given caches, and is what ``torchrun --nproc_per_node N -m predzoo train``
launches for multi-process training.
"""

from __future__ import annotations

import argparse
import json
import statistics
import sys
from pathlib import Path
from typing import Any

from rich.console import Console
from rich.table import Table

from predzoo.commands.checks import check_dataroot_folder, check_model, check_training_args
from predzoo.commands.data import progress_bar, synth_progress
from predzoo.data.adapter import DEFAULT_DATASET
from predzoo.errors import PredzooError
from predzoo.run_config import RECIPES, RunConfig
from predzoo.training.budgets import BUDGETS, RUN_DEFAULT, budget

#: wide enough for the metrics table when output goes to a file or a CI log
console = Console(width=None if sys.stdout.isatty() else 160)
#: columns of the printed table, in order
TABLE_METRICS = (
    "minADE_1",
    "minADE_5",
    "minADE_10",
    "minFDE_1",
    "MissRate_2_5",
    "MissRate_2_10",
    "OffRoadRate",
)


def _common(p: argparse.ArgumentParser) -> None:
    p.add_argument("--encoder", default="gat2", help="encoder preset of registry.toml (default gat2)")
    p.add_argument("--decoder", default="pgp", help="decoder preset of registry.toml (default pgp)")
    p.add_argument(
        "--budget",
        default=RUN_DEFAULT,
        help=f"training budget: {', '.join(BUDGETS)} (default {RUN_DEFAULT}; quick for a first look in minutes, "
        "standard for the leaderboard's 16 + 44 epochs)",
    )
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--pretrain-epochs", type=int, default=None)
    p.add_argument("--finetune-epochs", type=int, default=None)
    p.add_argument(
        "--patience",
        type=int,
        default=None,
        help="stop fine-tuning after N epochs without a better validation minADE_10 (0: off)",
    )
    p.add_argument("--batch-size", type=int, default=None)
    p.add_argument("--lr", type=float, default=None)
    p.add_argument(
        "--recipe",
        default=None,
        help="optimiser settings on top of the budget: paper (Adam 1e-4) or reference (AdamW 1e-3, halved every 10 epochs)",
    )
    p.add_argument("--optimizer", default=None, help="adam (paper) or adamw_step (reference code)")
    p.add_argument(
        "--lr-schedule",
        default=None,
        help="step (lr halved every --lr-step-epochs; the reference's) or cosine (annealed to 1%% of lr)",
    )
    p.add_argument("--lr-step-epochs", type=int, default=None, help="epochs between halvings (0: constant)")
    add_sample_flags(p)
    p.add_argument("--device", default="cpu", help="torch device: cpu, cuda, cuda:N (default cpu)")
    p.add_argument("--resume", action="store_true", help="continue the run in --out from its last checkpoint")
    p.add_argument(
        "--init-from",
        default=None,
        metavar="MODEL",
        help="fine-tune: start from a shipped model (`predzoo models`), a run folder or a checkpoint file;"
        " its encoder's and decoder's shapes must match --encoder and --decoder",
    )


def add_parser(sub: argparse._SubParsersAction) -> None:
    run = sub.add_parser("run", help="train and evaluate one combination end to end (SUMO-town by default)")
    _common(run)
    run.add_argument(
        "--dataroot",
        type=Path,
        default=None,
        help="the dataset's dataroot (default: SUMO-town, written in --dataset's format)",
    )
    run.add_argument(
        "--dataset",
        default=DEFAULT_DATASET,
        help=f"a dataset plugin (default {DEFAULT_DATASET}, the devkit's format and SUMO-town's; av2, …)",
    )
    run.add_argument("--version", default="v1.0-trainval")
    run.add_argument(
        "--splits",
        default="train,train_val,val",
        help="train, model-selection and test splits (comma-separated)",
    )
    run.add_argument(
        "--preset", default="quick", help="SUMO-town preset when no --dataroot (quick, full, leaderboard)"
    )
    run.add_argument("--seeds", type=int, default=1, help="train this many seeds and report mean ± std")
    run.add_argument("--out", type=Path, default=Path("runs"), help="parent folder of the run folders")
    run.add_argument("--workers", type=int, default=2, help="processes for cache preparation")
    run.set_defaults(func=run_command)

    train = sub.add_parser("train", help="train on prepared caches (torchrun-compatible)")
    _common(train)
    train.add_argument("--train-cache", type=Path, required=True)
    train.add_argument("--val-cache", type=Path, required=True)
    train.add_argument("--out", type=Path, required=True, help="run folder")
    train.set_defaults(func=train_command)


def run_config_from_args(args: argparse.Namespace, seed: int | None = None) -> RunConfig:
    fields: dict[str, Any] = {"encoder": args.encoder, "decoder": args.decoder, **budget(args.budget)}
    fields["seed"] = args.seed if seed is None else seed
    if args.recipe is not None:
        fields.update(RECIPES[args.recipe])
    names = ("pretrain_epochs", "finetune_epochs", "patience", "batch_size", "lr", "optimizer")
    for name in (*names, "lr_schedule", "lr_step_epochs"):
        value = getattr(args, name)
        if value is not None:
            fields[name] = value
    fields.update(sample_counts(args))
    if not getattr(args, "init_from", None):
        return RunConfig.from_dict(fields)
    from predzoo.training.trainer import check_init_from

    return check_init_from(RunConfig.from_dict({**fields, "init_from": args.init_from}))


def add_sample_flags(p: argparse.ArgumentParser) -> None:
    p.add_argument(
        "--train-samples",
        type=int,
        default=None,
        help="trajectory samples per target in training (paper: 200)",
    )
    p.add_argument(
        "--eval-samples", type=int, default=None, help="trajectory samples per target at evaluation (1000)"
    )
    p.add_argument("--num-samples", type=int, default=None, help="set both sample counts at once")


def sample_counts(args: argparse.Namespace) -> dict[str, int]:
    """The RunConfig sample fields the flags set (``--num-samples`` both, the specific flags win)."""
    out = {}
    if args.num_samples is not None:
        out = {"train_samples": args.num_samples, "eval_samples": args.num_samples}
    for name in ("train_samples", "eval_samples"):
        if getattr(args, name) is not None:
            out[name] = getattr(args, name)
    return out


class TrainingView:
    """Rich progress for training: one bar for epochs, one for the steps of the current epoch."""

    def __init__(self, bar: Any, label: str) -> None:
        self.bar, self.label = bar, label
        self.epochs = bar.add_task(f"{label} epochs", total=None)
        self.steps = bar.add_task("steps", total=None)

    def __call__(self, event: dict[str, Any]) -> None:
        kind = event["event"]
        if kind == "start":
            self.bar.update(self.epochs, total=event["epochs"], completed=event["start_epoch"])
            self.bar.update(self.steps, total=event["steps_per_epoch"], completed=0)
        elif kind == "step":
            losses = " ".join(
                f"{k} {v:.3f}" for k, v in event.items() if k not in ("event", "epoch", "step", "stage")
            )
            self.bar.update(
                self.steps,
                completed=event["step"] + 1,
                description=f"epoch {event['epoch']} {event['stage']}: {losses}",
            )
        elif kind == "epoch":
            val = event.get("val_minADE_10")
            note = f" (val minADE_10 {val:.3f})" if val is not None else ""
            self.bar.update(
                self.epochs, completed=event["epoch"] + 1, description=f"{self.label} epochs{note}"
            )
            self.bar.update(self.steps, completed=0)


def train_command(args: argparse.Namespace) -> int:
    from predzoo.training.trainer import check_run_folder, init_distributed, train

    check_training_args(args)
    check_model(args.encoder, args.decoder)
    run = run_config_from_args(args)
    distributed = init_distributed()
    import torch.distributed as dist

    rank = dist.get_rank() if distributed else 0
    if rank == 0:
        check_run_folder(args.out, run)  # rank 0 alone writes; torchrun stops the others if it refuses
        with progress_bar() as bar:
            result = train(
                run,
                args.train_cache,
                args.val_cache,
                args.out,
                resume=args.resume,
                device=args.device,
                on_event=TrainingView(bar, f"{run.encoder}+{run.decoder}"),
            )
        console.print(
            f"best epoch {result.best_epoch}: val minADE_10 {result.best_metric:.3f}; checkpoints in {args.out}"
        )
    else:
        train(run, args.train_cache, args.val_cache, args.out, resume=args.resume, device=args.device)
    if distributed:
        dist.destroy_process_group()
    return 0


def run_command(args: argparse.Namespace) -> int:
    from predzoo import pipeline
    from predzoo.evaluation.metrics import format_table, json_metrics
    from predzoo.training.trainer import check_run_folder, train

    check_training_args(args)
    check_model(args.encoder, args.decoder)
    check_dataroot_folder(args.dataroot)
    if len(args.splits.split(",")) != 3:
        raise PredzooError(f"--splits needs three comma-separated split names, got {args.splits!r}")
    for k in range(args.seeds):  # every seed's folder, before any simulation or cache
        run = run_config_from_args(args, seed=args.seed + k)
        check_run_folder(run_folder(args.out, run), run)
    seeds_json = args.out / f"{args.encoder}-{args.decoder}-seeds.json"
    if args.seeds > 1 and (args.out / "metrics.md").exists() and not seeds_json.exists():
        raise PredzooError(
            f"--out {args.out} holds a metrics.md that no predzoo run of several seeds wrote ({seeds_json.name}"
            " is missing): the summary would overwrite it; pick another folder"
        )
    with progress_bar() as bar:
        if args.dataroot is None:
            task = bar.add_task("SUMO-town", total=100)
            source = pipeline.sumo_town(args.preset, 0, synth_progress(bar, task), dataset=args.dataset)
        else:
            names = args.splits.split(",")
            source = pipeline.DataSource(args.dataroot, args.version, *names, dataset=args.dataset)
        caches = {}
        for split in (source.train, source.select, source.test):
            task = bar.add_task(f"cache {split}", total=None)
            caches[split] = pipeline.ensure_cache(
                source,
                split,
                workers=args.workers,
                progress=lambda d, t, task=task: bar.update(task, completed=d, total=t),
            )
            bar.update(task, completed=1, total=1)

        results: list[dict[str, float]] = []
        baseline: dict[str, float] | None = None
        run_dirs = []
        for k in range(args.seeds):
            run = run_config_from_args(args, seed=args.seed + k)
            run_dir = run_folder(args.out, run)
            if (run_dir / "metrics.json").is_file() and not args.resume:
                raise PredzooError(
                    f"{run_dir} already holds a finished run; pass --resume to reuse it, or pick --out"
                )
            train(
                run,
                caches[source.train],
                caches[source.select],
                run_dir,
                resume=args.resume,
                device=args.device,
                on_event=TrainingView(bar, f"{run.encoder}+{run.decoder} seed {run.seed}"),
            )
            task = bar.add_task(f"evaluate {source.test}", total=None)
            metrics, baseline = pipeline.score_run(
                run_dir,
                caches[source.test],
                source,
                device=args.device,
                progress=lambda d, t, task=task: bar.update(task, completed=d, total=t),
            )
            results.append(metrics)
            run_dirs.append(run_dir)

    rows = {f"{args.encoder} + {args.decoder}": results}
    if baseline is not None:
        rows["constant velocity"] = [baseline]
    columns = dataset_table_metrics(args.dataset) or TABLE_METRICS
    table = format_table(rows, columns)
    console.print(table_to_rich(rows, columns, title=f"{source.test} split of {source.dataroot}"))
    summary_dir = run_dirs[0] if len(run_dirs) == 1 else args.out
    (summary_dir / "metrics.md").write_text(table + "\n")
    if len(results) > 1:
        seeds = [json_metrics(r) for r in results]
        seeds_json.write_text(json.dumps(seeds, indent=1, allow_nan=False))
    console.print(f"outputs: {', '.join(str(d) for d in run_dirs)}")
    return 0


def run_folder(out: Path, run: RunConfig) -> Path:
    """The folder under ``run --out`` that trains ``run``."""
    return out / f"{run.encoder}-{run.decoder}-seed{run.seed}"


def dataset_table_metrics(dataset: str) -> tuple[str, ...] | None:
    """The columns a dataset plugin's tables show (its ``table_metrics``; None: the default columns)."""
    from predzoo.registry import get_dataset_cls

    return get_dataset_cls(dataset).table_metrics


def table_to_rich(rows: dict[str, list[dict[str, float]]], metrics: tuple[str, ...], title: str) -> Table:
    table = Table(title=title)
    table.add_column("model")
    for m in metrics:
        table.add_column(m, justify="right")
    for name, runs in rows.items():
        cells = []
        for m in metrics:
            values = [r[m] for r in runs if m in r]
            if not values:
                cells.append("–")
            elif len(values) == 1:
                cells.append(f"{values[0]:.3f}")
            else:
                cells.append(f"{statistics.mean(values):.3f} ± {statistics.stdev(values):.3f}")
        table.add_row(name, *cells)
    return table
