"""``predzoo leaderboard``: train and score every registered combination and write the paper's tables.

Reads the tables and rows of ``registry.toml`` (plus the rows plugins add) and trains each distinct
encoder × decoder × seed once, on the same data, budget and seeds, each in its own worker process.
Writes, into ``--out`` (default ``leaderboard/``): ``leaderboard.md`` (every table, the paper's findings
checked on this data, failed runs, every run), ``tables/<table>.md`` and ``.csv``, ``plots/<table>.png``,
``findings.json``, ``runs.json`` and ``runs/<run>/`` (checkpoints, ``metrics.json``, logs).

Rerunning the same command trains only what has not finished: finished runs are reused, a run that
was killed continues from its ``last.pt``, and failed runs are tried again.

Examples::

    predzoo leaderboard                                  # SUMO-town leaderboard preset, budget quick, every table
    predzoo leaderboard --tables encoder,decoder --seeds 3 --jobs 2
    predzoo leaderboard --shard 1/4 --out lb-1           # on four machines, then:
    predzoo leaderboard --merge lb-1 lb-2 lb-3 lb-4 --out leaderboard
    predzoo leaderboard --shard auto --out lb-$SLURM_ARRAY_TASK_ID   # in an sbatch --array job
    predzoo leaderboard --executor ray --ray-address head:6379 --cpus-per-run 2 --seeds 3
    # the paper's setting: real nuScenes (prediction-challenge splits) and a GPU
    predzoo leaderboard --dataroot /data/nuscenes --version v1.0-trainval --budget paper --device cuda --seeds 3
    predzoo leaderboard --dataset av2 --dataroot /data/av2 --budget full --device cuda
"""

from __future__ import annotations

import argparse
from pathlib import Path
from typing import TYPE_CHECKING, Any

from rich.console import Console
from rich.markdown import Markdown

from predzoo.commands.checks import check_dataroot_folder, check_leaderboard_args, check_training_args
from predzoo.commands.data import progress_bar
from predzoo.commands.run import add_sample_flags, sample_counts
from predzoo.data.adapter import DEFAULT_DATASET
from predzoo.errors import PredzooError

if TYPE_CHECKING:
    from predzoo.leaderboard import Plan

console = Console()

#: ``--flag`` → RunConfig field, set on top of the budget
OVERRIDES = ("pretrain_epochs", "finetune_epochs", "patience", "batch_size", "train_limit", "val_limit")


def add_parser(sub: argparse._SubParsersAction) -> None:
    p = sub.add_parser(
        "leaderboard",
        help="train and score every registered combination; write the paper's Tables 2–5",
        description=(__doc__ or "").replace("``", "").replace("::\n", ":\n"),  # the docstring, as plain text
        formatter_class=argparse.RawDescriptionHelpFormatter,
    )
    _add_sweep_flags(p)
    _add_executor_flags(p)
    p.add_argument(
        "--out", type=Path, default=Path("leaderboard"), help="output folder (default leaderboard/)"
    )
    p.add_argument(
        "--merge",
        type=Path,
        nargs="+",
        default=None,
        metavar="DIR",
        help="join the outputs of several shards into --out and write the tables (trains nothing)",
    )
    p.add_argument(
        "--rescore",
        action="store_true",
        help="score every finished run of --out again from its kept best.pt (this predzoo's metrics, the "
        "sweep's test split) and rewrite the tables (trains nothing)",
    )
    _add_data_flags(p)
    p.add_argument(
        "--registry",
        type=Path,
        default=None,
        help="registry.toml to read (default: $PREDZOO_REGISTRY, ./registry.toml)",
    )
    p.add_argument("--device", default="cpu", help="torch device of every run (cpu, cuda)")
    p.add_argument("--workers", type=int, default=2, help="processes for cache preparation")
    p.add_argument(
        "--dry-run", action="store_true", help="list the runs (and which are finished), train nothing"
    )
    g = p.add_argument_group("overrides of the budget (RunConfig fields)")
    for name in OVERRIDES:
        g.add_argument(f"--{name.replace('_', '-')}", type=int, default=None, dest=name)
    add_sample_flags(g)
    p.set_defaults(func=leaderboard_command)


def _add_sweep_flags(p: argparse.ArgumentParser) -> None:
    """What the sweep trains: its tables, data preset, budget and seeds."""
    p.add_argument(
        "--tables",
        default="all",
        help="comma-separated: all, encoder (Table 2), decoder (Table 3), diversity (Tables 4, 5), "
        "decoders (every registered decoder with gat2), heads (PGP, MTP, MultiPath, CoverNet, MTR), or table names of registry.toml (default all)",
    )
    p.add_argument(
        "--preset",
        default="leaderboard",
        help="SUMO-town preset when no --dataroot: leaderboard (240 / 96 / 120 scenes, one target per agent "
        "and scene; the default), quick, full",
    )
    p.add_argument(
        "--budget",
        default="quick",
        help="training budget: tiny (smoke test), quick (2 CPU cores), short (8 + 22 epochs, 3 seeds), "
        "standard (16 + 44 epochs, the committed tables, 3 seeds), full (workstation), "
        "paper (the paper's schedule, for real nuScenes on a GPU); default quick",
    )
    p.add_argument(
        "--seeds",
        type=int,
        default=None,
        help="seeds per combination (default 3 for the short and standard budgets, else 1); cells show mean ± 95 %% "
        "interval, and comparisons decide only with 2 or more",
    )
    p.add_argument("--seed", type=int, default=0, help="first seed (default 0)")


def _add_executor_flags(p: argparse.ArgumentParser) -> None:
    """Where and how many runs train at once, and which shard of them this command takes."""
    p.add_argument(
        "--jobs",
        type=int,
        default=None,
        help="runs trained at once, each in its own process (default 1; with Ray: as many as the cluster holds)",
    )
    p.add_argument(
        "--cpus-per-run",
        type=int,
        default=1,
        help="torch threads of each run (and the CPUs a Ray task reserves); fixed, so --jobs never "
        "changes a result (default 1)",
    )
    p.add_argument(
        "--executor",
        default="process",
        help="where runs train: process (a process pool on this machine) or ray (Ray tasks; pip install "
        "'predzoo[ray]')",
    )
    p.add_argument(
        "--ray-address",
        default=None,
        help="with --executor ray: host:port (or auto) of an existing Ray cluster; default: a local Ray",
    )
    p.add_argument(
        "--gpus-per-run", type=float, default=0.0, help="with --executor ray: GPUs each task reserves"
    )
    p.add_argument(
        "--shard",
        default="1/1",
        help="run only shard i of n (i/n) of the runs, or auto: the SLURM array task's; see --merge",
    )


def _add_data_flags(p: argparse.ArgumentParser) -> None:
    p.add_argument("--dataroot", type=Path, default=None, help="the dataset's dataroot (default: SUMO-town)")
    p.add_argument(
        "--dataset",
        default=DEFAULT_DATASET,
        help=f"a dataset plugin (default {DEFAULT_DATASET}; av2, …); without --dataroot, SUMO-town in its format",
    )
    p.add_argument("--version", default="v1.0-trainval", help="table version under --dataroot")
    p.add_argument(
        "--splits",
        default="train,train_val,val",
        help="train, model-selection and test splits, comma-separated (default train,train_val,val)",
    )


def _source(args: argparse.Namespace) -> tuple[Any, str | None]:
    from predzoo import pipeline

    if args.dataroot is None:
        with progress_bar() as bar:
            task = bar.add_task("SUMO-town", total=1.0)
            source = pipeline.sumo_town(
                args.preset,
                0,
                progress=lambda stage, f: bar.update(task, completed=f, description=f"SUMO-town: {stage}"),
                dataset=args.dataset,
            )
        return source, args.preset
    names = args.splits.split(",")
    if len(names) != 3:
        raise PredzooError(f"--splits needs three comma-separated split names, got {args.splits!r}")
    return pipeline.DataSource(args.dataroot, args.version, *names, dataset=args.dataset), None


def _commands(args: argparse.Namespace) -> list[str]:
    """This command line, and for ``--merge`` first those of the shards it joins (from their runs.json)."""
    from predzoo.leaderboard.runner import RUNS_JSON, read_recorded

    shards = [c for d in args.merge or [] for c in read_recorded(Path(d) / RUNS_JSON)["commands"]]
    mine = getattr(args, "command_line", None)
    return [*shards, *([mine] if mine else [])]


def _machines(args: argparse.Namespace) -> list[str]:
    """Where the runs trained: the shards' machines for ``--merge`` (merging trains nothing), else this
    machine, or for Ray the cluster with this machine as its driver."""
    from predzoo.leaderboard.runner import RUNS_JSON, read_recorded
    from predzoo.machine import describe

    if args.merge:
        return [m for d in args.merge for m in read_recorded(Path(d) / RUNS_JSON)["machines"]]
    if getattr(args, "executor", "process") == "ray":
        where = f"the Ray cluster at {args.ray_address}" if args.ray_address else "a local Ray cluster"
        return [f"{where}; driver: {describe()}"]
    return [describe()]


def _summary(out: Path, records: list[Any], written: dict[str, Path]) -> int:
    from predzoo.leaderboard.runner import DONE, ELSEWHERE, FAILED

    failed = [r for r in records if r.state == FAILED]
    done = sum(r.state == DONE for r in records)
    text = (out / "leaderboard.md").read_text()
    for later in ("## Training: did every run converge?", "## Failed runs", "## Runs"):
        text = text.split(later)[0]  # the console gets the tables and findings; the file has the rest
    console.print(Markdown(text))
    for r in failed:
        console.print(f"[bold red]failed[/] {r.name}: {r.error}", soft_wrap=True, highlight=False)
    elsewhere = sum(r.state == ELSEWHERE for r in records)
    note = f", {elsewhere} in other shards" if elsewhere else ""
    console.print(f"{done} done, {len(failed)} failed{note}; report: {written['leaderboard.md']}")
    return 1 if failed else 0


def leaderboard_command(args: argparse.Namespace) -> int:
    from predzoo.leaderboard import Runner, write_report
    from predzoo.leaderboard.view import LeaderboardView

    if args.merge and args.rescore:
        raise PredzooError("--rescore works on one output folder (--out): re-score each shard, then --merge")
    if args.merge:
        return _merge_command(args)
    if args.rescore:
        return _rescore_command(args)
    plan, shard = _plan(args)
    if args.dry_run:
        _list_runs(plan, shard, args.out)
        return 0
    caches = _prepare_caches(plan, args.workers)
    executor, jobs = _executor(args)
    runner = Runner(
        plan, args.out, caches, jobs=jobs, shard=shard, cpus_per_run=args.cpus_per_run, executor=executor
    )
    view = LeaderboardView(runner.records, console=console)
    runner.on_change = view.changed
    try:
        with view:
            runner.run()
    finally:
        written = write_report(
            plan,
            runner.records,
            args.out,
            [args.shard],
            commands=_commands(args),
            machines=_machines(args),
        )
    return _summary(args.out, runner.records, written)


def _merge_command(args: argparse.Namespace) -> int:
    """``--merge``: join the shards' outputs and write the report; trains nothing."""
    from predzoo.leaderboard import merge, write_report

    plan, records, shards = merge(args.merge)
    written = write_report(
        plan, records, args.out, shards, commands=_commands(args), machines=_machines(args)
    )
    return _summary(args.out, records, written)


def _rescore_command(args: argparse.Namespace) -> int:
    """``--rescore``: score --out's finished runs again from their best.pt and rewrite the report."""
    from predzoo.leaderboard import write_report
    from predzoo.leaderboard.rescore import rescore

    with progress_bar() as bar:
        task = bar.add_task("re-score", total=None)
        cache_tasks: dict[str, Any] = {}

        def cache_progress(split: str, done: int, total: int) -> None:
            if split not in cache_tasks:
                cache_tasks[split] = bar.add_task(f"cache {split}", total=None)
            bar.update(cache_tasks[split], completed=done, total=total)

        done = rescore(
            args.out,
            device=args.device,
            workers=args.workers,
            on_run=lambda rec, i, n: bar.update(
                task, completed=i, total=n, description=f"re-score {rec.name}"
            ),
            cache_progress=cache_progress,
        )
    for name in done.without_checkpoint:
        console.print(f"[yellow]kept as it was[/] {name}: no best.pt in its folder", highlight=False)
    written = write_report(
        done.plan, done.records, args.out, done.shards, commands=_commands(args), machines=[]
    )
    for name, error in done.failed.items():
        console.print(f"[bold red]re-scoring failed[/] {name}: {error}", soft_wrap=True, highlight=False)
    console.print(f"re-scored {len(done.rescored)} run(s) from their best.pt", highlight=False)
    status = _summary(args.out, done.records, written)
    return 1 if done.failed else status


def _plan(args: argparse.Namespace) -> tuple[Plan, tuple[int, int]]:
    """The checked arguments as a plan, with this command's shard; SUMO-town is built here if needed."""
    from predzoo.leaderboard import DataSpec, build_plan, parse_shard

    check_training_args(args)
    if args.seeds is None:
        from predzoo.training.budgets import default_seeds

        args.seeds = default_seeds(args.budget)
    check_dataroot_folder(args.dataroot)
    check_leaderboard_args(args)
    shard = parse_shard(args.shard)
    source, preset = _source(args)
    overrides = {k: getattr(args, k) for k in OVERRIDES if getattr(args, k) is not None}
    overrides.update(sample_counts(args))
    plan = build_plan(
        DataSpec.of(source, preset),
        tables=[t.strip() for t in args.tables.split(",") if t.strip()],
        budget=args.budget,
        seeds=args.seeds,
        first_seed=args.seed,
        overrides=overrides,
        registry=args.registry,
        device=args.device,
    )
    return plan, shard


def _list_runs(plan: Plan, shard: tuple[int, int], out: Path) -> None:
    """``--dry-run``: each run with its key and what would become of it."""
    from predzoo.leaderboard.runner import read_finished

    mine = {r.key for r in plan.shard(*shard)}
    for run in plan.runs:
        state = (
            "cannot be built: " + run.error
            if run.error
            else "other shard"
            if run.key not in mine
            else "finished"
            if read_finished(run, out / "runs" / run.folder)
            else "to train"
        )
        console.print(f"{run.name:40s} {run.key}  {state}", highlight=False, soft_wrap=True)


def _prepare_caches(plan: Plan, workers: int) -> dict[str, Path]:
    """The plan's caches, built where missing, with a progress bar per split."""
    from predzoo.leaderboard import prepare_caches

    with progress_bar() as bar:
        tasks: dict[str, Any] = {}

        def progress(split: str, done: int, total: int) -> None:
            if split not in tasks:
                tasks[split] = bar.add_task(f"cache {split}", total=None)
            bar.update(tasks[split], completed=done, total=total)

        return prepare_caches(plan.data, workers=workers, progress=progress)


def _executor(args: argparse.Namespace) -> tuple[Any, int]:
    """The Ray executor for ``--executor ray`` (None: the process pool), and how many runs train at once."""
    if args.executor != "ray":
        return None, args.jobs or 1
    from predzoo.leaderboard.ray_executor import RayExecutor

    executor = RayExecutor(args.ray_address, cpus_per_run=args.cpus_per_run, gpus_per_run=args.gpus_per_run)
    jobs = args.jobs or 1
    if args.jobs is None:
        executor.open()
        jobs = executor.capacity()
    return executor, jobs
