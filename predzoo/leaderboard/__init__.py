"""The leaderboard: train and score every registered combination, regenerate the paper's Tables 2–5.

Example::

    plan = build_plan(DataSpec.of(source), tables=["encoder", "decoder"], budget="tiny", seeds=3)
    records = run_leaderboard(plan, Path("leaderboard"), jobs=2)
    write_report(plan, records, Path("leaderboard"))

:mod:`~predzoo.leaderboard.plan` resolves the tables and the distinct runs behind them,
:mod:`~predzoo.leaderboard.runner` trains each in a worker process (:mod:`~predzoo.leaderboard.worker`),
:mod:`~predzoo.leaderboard.view` shows them live. :mod:`~predzoo.leaderboard.results` gathers each table
row's finished seeds, :mod:`~predzoo.leaderboard.tables` renders them and compares each row with the full
model (:mod:`~predzoo.leaderboard.stats`), and :mod:`~predzoo.leaderboard.report` writes the tables, the
charts and the paper's findings (:mod:`~predzoo.leaderboard.findings`); :mod:`~predzoo.leaderboard.outputs`
reads an output folder back and merges shards. ``predzoo leaderboard`` (:mod:`predzoo.commands.leaderboard`)
is the command line around them.
"""

from __future__ import annotations

from pathlib import Path

from rich.console import Console

from predzoo.leaderboard.findings import Finding, findings
from predzoo.leaderboard.outputs import merge
from predzoo.leaderboard.plan import DataSpec, Plan, Run, Table, build_plan, parse_shard
from predzoo.leaderboard.report import write_report
from predzoo.leaderboard.runner import Executor, Runner, RunRecord, prepare_caches

__all__ = [
    "DataSpec",
    "Executor",
    "Finding",
    "Plan",
    "Run",
    "RunRecord",
    "Runner",
    "Table",
    "build_plan",
    "findings",
    "merge",
    "parse_shard",
    "prepare_caches",
    "run_leaderboard",
    "write_report",
]


def run_leaderboard(
    plan: Plan,
    out: Path,
    *,
    jobs: int = 1,
    shard: tuple[int, int] = (1, 1),
    caches: dict[str, Path] | None = None,
    console: Console | None = None,
    live: bool | None = None,
    workers: int = 2,
    launcher: str | None = None,
    cpus_per_run: int = 1,
    executor: Executor | None = None,
) -> list[RunRecord]:
    """Prepare the caches (unless given), run this shard's unfinished runs with a live view, return every record.

    :param launcher: ``forkserver`` or ``subprocess`` (default: :func:`~predzoo.leaderboard.runner.default_launcher`).
    :param cpus_per_run: torch threads of each run (results do not depend on ``jobs``).
    :param executor: run workers elsewhere, e.g. :class:`~predzoo.leaderboard.ray_executor.RayExecutor`.
    """
    from predzoo.leaderboard.view import LeaderboardView

    caches = caches or prepare_caches(plan.data, workers=workers)
    runner = Runner(
        plan,
        Path(out),
        caches,
        jobs=jobs,
        shard=shard,
        launcher=launcher,
        cpus_per_run=cpus_per_run,
        executor=executor,
    )
    view = LeaderboardView(runner.records, console=console, live=live)
    runner.on_change = view.changed
    with view:
        runner.run()
    return runner.records
