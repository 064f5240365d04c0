"""``predzoo models``: the trained models that ship inside predzoo; their cards, checks, and shipping more.

``predzoo models`` lists them, ``predzoo models card NAME`` prints one's card, ``predzoo models check``
re-scores them on the small check split and compares with their stored values, and ``predzoo models
ship --from LEADERBOARD --out ZOO`` writes a zoo from a finished leaderboard (what a release does).
"""

from __future__ import annotations

import argparse
import json
import math
import sys
from pathlib import Path

from rich.console import Console
from rich.table import Table

from predzoo.errors import PredzooError

console = Console(width=None if sys.stdout.isatty() else 160)
#: the columns ``predzoo models`` shows
HEADLINE = ("minADE_5", "minADE_10", "MissRate_2_10", "OffRoadRate")


def add_parser(sub: argparse._SubParsersAction) -> None:
    models = sub.add_parser(
        "models",
        help="the trained models that ship with predzoo (list, card, check, ship)",
        description="List the shipped models: one per leaderboard row, the seed nearest the row's median.",
    )
    models.add_argument("--json", action="store_true", help="print the models' index entries as JSON")
    models.add_argument(
        "--zoo", type=Path, default=None, help="a zoo folder `models ship` wrote (default: the package's)"
    )
    models.set_defaults(func=list_command)
    actions = models.add_subparsers(dest="action", metavar="ACTION")

    card = actions.add_parser("card", help="print a shipped model's card (Markdown)")
    card.add_argument("name")
    card.set_defaults(func=card_command)

    check = actions.add_parser(
        "check",
        help="re-score shipped models on the check split (SUMO-town tiny val) and compare with their stored values",
    )
    check.add_argument("names", nargs="*", help="models to check (default: the one CI checks)")
    check.add_argument("--all", action="store_true", help="check every shipped model")
    check.add_argument("--workers", type=int, default=2, help="processes for preparing the check cache")
    check.set_defaults(func=check_command)

    ship = actions.add_parser(
        "ship", help="write a zoo (weights, cards, check values) from a finished leaderboard folder"
    )
    ship.add_argument("--from", dest="source", type=Path, required=True, help="leaderboard output folder")
    ship.add_argument(
        "--out",
        type=Path,
        required=True,
        help="zoo folder to write: new, empty or a zoo (the package's is predzoo/zoo in a checkout)",
    )
    ship.add_argument("--workers", type=int, default=2, help="processes for preparing the check cache")
    ship.set_defaults(func=ship_command)
    for p in (card, check):  # after the action too; SUPPRESS keeps a --zoo given before it
        p.add_argument(
            "--zoo", type=Path, default=argparse.SUPPRESS, help="a zoo folder other than the package's"
        )


def _cell(value: float | None, mean: float | None, half: float | None) -> str:
    own = "–" if value is None or not math.isfinite(value) else f"{value:.3f}"
    if mean is None:
        return own
    row = f"{mean:.3f}" + (f"±{half:.3f}" if half is not None and math.isfinite(half) else "")
    return f"{own} · {row}"


def list_command(args: argparse.Namespace) -> int:
    from predzoo.zoo import read_zoo

    zoo = read_zoo(args.zoo)
    if args.json:
        print(json.dumps([m.to_json() for m in zoo.models], indent=1))
        return 0
    if not zoo.models:
        console.print(f"no shipped models in {zoo.folder}")
        return 0
    data = zoo.source.get("data", {})
    synth = zoo.source.get("synth", {})
    trained = (
        f"SUMO-town {data.get('preset')} (seed {synth.get('seed', '?')}), split {data.get('train')}"
        if data.get("preset")
        else f"{data.get('dataroot')}, split {data.get('train')}"
    )
    budgets = sorted({m.budget for m in zoo.models})
    table = Table(
        title=f"shipped models · trained on {trained}, budget {', '.join(budgets)} · scored on {data.get('test')}"
    )
    for col in ("name", "encoder", "decoder", "seed", "params", *HEADLINE):
        table.add_column(col, justify="right" if col in ("seed", "params", *HEADLINE) else "left")
    for m in zoo.models:
        cells = [_cell(m.metrics.get(k), m.row_mean.get(k), m.row_half_width.get(k)) for k in HEADLINE]
        table.add_row(m.name, m.encoder, m.decoder, str(m.seed), f"{m.parameters:,}", *cells)
    console.print(table)
    console.print(
        "cells: the model's value · its row's mean ± 95 % interval over seeds and scene-clustered targets;"
        " each model is its row's seed nearest the median minADE_10. `predzoo models card NAME` for more;"
        " `predzoo.from_pretrained(NAME)` or `--model NAME` to use one.",
        soft_wrap=True,
        highlight=False,
    )
    return 0


def card_command(args: argparse.Namespace) -> int:
    from predzoo.zoo import shipped

    print(shipped(args.name, args.zoo).card_text(), end="")
    return 0


def check_command(args: argparse.Namespace) -> int:
    """Re-score models on the check split; exit 1 with each moved metric where any moved."""
    from predzoo.commands.data import progress_bar, synth_progress
    from predzoo.leaderboard.zoo_check import CHECK_TOLERANCE, check_split, recheck
    from predzoo.zoo import read_zoo

    zoo = read_zoo(args.zoo)
    names = zoo.names() if args.all else args.names or [zoo.check.get("model")]
    if not names or names == [None]:
        raise PredzooError(f"no shipped models in {zoo.folder} to check")
    for name in names:
        zoo.get(name)  # an unknown name fails before any simulation
    with progress_bar() as bar:
        task = bar.add_task("SUMO-town tiny", total=100)
        split = check_split(args.workers, synth_progress(bar, task))
    failed = 0
    for name in names:
        changes = recheck(name, split, args.zoo)
        if changes:
            failed += 1
            console.print(
                f"[red]{name}: {len(changes)} metric(s) moved[/]: " + "; ".join(changes), soft_wrap=True
            )
        else:
            console.print(
                f"{name}: every metric within {CHECK_TOLERANCE:g} of its stored value",
                highlight=False,
            )
    return 1 if failed else 0


def ship_command(args: argparse.Namespace) -> int:
    from predzoo.commands.data import progress_bar, synth_progress
    from predzoo.leaderboard.ship import ship
    from predzoo.leaderboard.zoo_check import CheckSplit, check_split

    out = args.out
    with progress_bar() as bar:

        def split() -> CheckSplit:  # made once --from and --out have passed their checks
            task = bar.add_task("SUMO-town tiny", total=100)
            return check_split(args.workers, synth_progress(bar, task))

        models, left = ship(args.source, out, split, on_model=lambda n: bar.console.print(f"shipping {n}"))
    for line in left:
        console.print(f"not shipped: {line}", soft_wrap=True, highlight=False)
    size = sum(m.weights_path.stat().st_size for m in models)
    console.print(f"{len(models)} models in {out} ({size / 1e6:.1f} MB of weights)")
    return 0
