"""``predzoo data``: write datasets (``fixture``, ``synth``) and prepare caches (``prepare``)."""

from __future__ import annotations

import argparse
import json
from pathlib import Path

from rich.console import Console
from rich.progress import (
    BarColumn,
    MofNCompleteColumn,
    Progress,
    TextColumn,
    TimeElapsedColumn,
    TimeRemainingColumn,
)
from rich.table import Table

from predzoo.data.adapter import DEFAULT_DATASET
from predzoo.errors import PredzooError
from predzoo.scene_config import SceneConfig

console = Console()


def add_parser(sub: argparse._SubParsersAction) -> None:
    data = sub.add_parser("data", help="write datasets and prepare caches")
    dsub = data.add_subparsers(dest="data_command", metavar="ACTION")
    data.set_defaults(func=lambda args: data.print_help() or 2)

    prep = dsub.add_parser("prepare", help="build the sample cache of one split (one pass, resumable)")
    prep.add_argument("--dataroot", required=True, type=Path, help="the dataset's dataroot")
    prep.add_argument(
        "--dataset",
        default=DEFAULT_DATASET,
        help=f"a dataset plugin (default {DEFAULT_DATASET}, SUMO-town's too; av2, …)",
    )
    prep.add_argument(
        "--version",
        default="v1.0-trainval",
        help="the table folder under the dataroot, for formats with one (nuScenes)",
    )
    prep.add_argument(
        "--split", required=True, help="nuScenes: a prediction-challenge split; av2: train, train_val, val"
    )
    prep.add_argument("--out", required=True, type=Path, help="cache folder")
    prep.add_argument("--workers", type=int, default=2, help="worker processes (default 2)")
    prep.add_argument("--shard-size", type=int, default=2048, help="samples per shard file")
    prep.add_argument("--limit", type=int, default=None, help="only the first N targets (smoke tests)")
    prep.add_argument("--config", type=Path, default=None, help="JSON file of SceneConfig overrides")
    prep.set_defaults(func=run_prepare)

    fix = dsub.add_parser("fixture", help="write the small test dataroot with a known junction geometry")
    fix.add_argument("--out", required=True, type=Path)
    fix.set_defaults(func=run_fixture)

    synth = dsub.add_parser("synth", help="simulate the SUMO-town default dataset (nuScenes or AV2 format)")
    synth.add_argument("--out", required=True, type=Path)
    synth.add_argument(
        "--dataset",
        "--format",
        dest="dataset",
        default=DEFAULT_DATASET,
        help=f"the dataset plugin whose format it is written in (default {DEFAULT_DATASET}; av2)",
    )
    synth.add_argument(
        "--preset",
        default="quick",
        help="quick (first run, CI), full, or leaderboard (many scenes, one target per agent and scene)",
    )
    synth.add_argument("--seed", type=int, default=0)
    synth.set_defaults(func=run_synth)


#: progress goes to stderr, so that a command's output (``--json``, a table piped on) stays clean
progress_console = Console(stderr=True)


def progress_bar() -> Progress:
    """The rich progress bar every long predzoo job shows (on stderr)."""
    return Progress(
        TextColumn("[bold]{task.description}"),
        BarColumn(),
        MofNCompleteColumn(),
        TimeElapsedColumn(),
        TimeRemainingColumn(),
        console=progress_console,
        transient=False,
    )


def synth_progress(bar: Progress, task: int):
    """A SUMO-town ``(stage, fraction)`` callback that moves a 0–100 % bar."""
    return lambda stage, frac: bar.update(
        task, completed=round(100 * frac), description=f"SUMO-town: {stage}"
    )


def run_prepare(args: argparse.Namespace) -> int:
    from predzoo.commands.checks import check_dataset, check_split
    from predzoo.data.cache import prepare
    from predzoo.data.cache_folder import check_cache_folder
    from predzoo.registry import get_dataset_cls, open_dataset

    check_dataset(args.dataset)
    check_split(args.dataset, args.split)
    check_cache_folder(args.out)  # prepare checks again under its lock; this is before any progress bar
    config = get_dataset_cls(args.dataset).default_scene()
    if args.config:
        config = SceneConfig.from_dict({**config.to_dict(), **json.loads(args.config.read_text())})
    with progress_bar() as bar:
        task = bar.add_task(f"prepare {args.split}", total=None)
        adapter = open_dataset(args.dataset, args.dataroot, version=args.version, scene=config)
        summary = prepare(
            adapter,
            args.split,
            args.out,
            workers=args.workers,
            shard_size=args.shard_size,
            limit=args.limit,
            progress=lambda done, total: bar.update(task, completed=done, total=total),
            release=True,
            on_wait=lambda message: bar.console.print(f"[yellow]{message}[/]", highlight=False),
        )
    table = Table(title=f"cache {summary.out}", show_header=False)
    table.add_row("samples written", f"{summary.written:,}")
    for reason, count in sorted(summary.skipped.items()):
        example = summary.skip_examples.get(reason)
        table.add_row(f"skipped: {reason}", f"{count:,}" + (f" (first: {example})" if example else ""))
    for label, text in describe_notes(summary.notes):
        table.add_row(label, text)
    table.add_row("shards built / reused", f"{summary.shards_built} / {summary.shards_reused}")
    table.add_row("time", f"{summary.seconds:.1f} s")
    table.add_row("bytes per sample", f"{summary.bytes_per_sample / 1024:.1f} KiB")
    console.print(table)
    return 0


def describe_notes(notes: dict[str, int]) -> list[tuple[str, str]]:
    """The preparation notes as table rows: motion states filled with 0 by whom and why, then the rest."""
    from predzoo.data.annotations import MOTION_GAP_NAMES

    rows, used = [], set()
    reasons = {"track_start": "at track starts", "time_gap": "after time gaps", "non_finite": "non-finite"}
    for who in ("target", "agent"):
        total = notes.get(f"{who}_states", 0)
        keys = [f"{who}_motion_filled_{name}" for name in MOTION_GAP_NAMES.values()]
        used.update([f"{who}_states", *keys])
        if not total:
            continue
        filled = sum(notes.get(k, 0) for k in keys)
        parts = ", ".join(
            f"{notes.get(k, 0):,} {reasons[name]}"
            for k, name in zip(keys, MOTION_GAP_NAMES.values(), strict=True)
        )
        rows.append(
            (f"{who} motion states filled with 0", f"{filled:,} of {total:,} ({filled / total:.1%}): {parts}")
        )
    for who in ("target", "agent"):
        key = f"{who}_poses_masked_non_finite"
        if notes.get(key):
            used.add(key)
            rows.append((f"{who} history poses masked", f"{notes[key]:,} (non-finite in the tables)"))
    rows += [(f"note: {k}", f"{v:,}") for k, v in sorted(notes.items()) if k not in used]
    return rows


def run_fixture(args: argparse.Namespace) -> int:
    from predzoo.synth.fixture import write_fixture

    path = write_fixture(args.out)
    console.print(f"fixture dataroot written: {path}")
    return 0


def run_synth(args: argparse.Namespace) -> int:
    from predzoo.commands.checks import check_dataset
    from predzoo.synth.sumo_town import check_preset

    check_dataset(args.dataset)
    try:
        check_preset(args.preset)
    except ValueError as exc:
        raise PredzooError(str(exc)) from None
    with progress_bar() as bar:
        task = bar.add_task(f"SUMO-town {args.preset}", total=100)
        report = synth_progress(bar, task)
        from predzoo.registry import get_dataset_cls

        root = get_dataset_cls(args.dataset).synthesize_sumo_town(args.out, args.preset, args.seed, report)
    console.print(f"SUMO-town dataroot ({args.dataset} format): {root}")
    return 0
