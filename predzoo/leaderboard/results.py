"""A leaderboard table's rows from the runs' records: each row's finished seeds, their per-target
values, and the decoder a ``choose`` row picked on the model-selection split.

This is what the report renders and what ``predzoo models ship`` picks a model per row from, so both read
one account of which runs a row holds.
"""

from __future__ import annotations

import dataclasses
import math
from collections.abc import Sequence
from dataclasses import dataclass
from pathlib import Path

from predzoo.evaluation.per_target import PER_TARGET, load_per_target
from predzoo.leaderboard.convergence import read_convergence
from predzoo.leaderboard.plan import Plan, Row, Table
from predzoo.leaderboard.runner import DONE, ELSEWHERE, FAILED, RunRecord
from predzoo.leaderboard.stats import PerTarget, align_per_target, row_interval, t_interval
from predzoo.training.trainer import SELECT_METRIC

#: decimals of every value the report prints
DIGITS = 3
BASELINE_LABEL = "Constant velocity (reference)"


def fmt_number(x: float) -> str:
    return f"{x:.{DIGITS}f}"


@dataclass
class RowResult:
    """One table row: the finished seeds' metrics and what became of the others."""

    row: Row
    metrics: list[dict[str, float]]
    records: list[RunRecord]
    baseline: bool = False
    #: the finished seeds' per-target values, in the order of ``metrics`` (empty: none loaded)
    per_target: list[PerTarget] = dataclasses.field(default_factory=list)

    def half_width(self, metric: str) -> float | None:
        """The cell's 95 % half-width over seeds and scene-clustered test targets (over seeds alone where
        per-target values are missing); None for one seed."""
        means = [x[metric] for x in self.metrics if metric in x]
        if len(means) < 2:
            return None
        per = self.per_target if len(self.per_target) == len(self.metrics) else [None] * len(self.metrics)
        (matrix,), clusters = align_per_target([per], [means], metric)
        if matrix.shape[1] == 1:
            return t_interval(means)[1]
        d = row_interval(matrix, clusters)
        return (d.high - d.low) / 2

    @property
    def total(self) -> int:
        return len(self.records)

    @property
    def failed(self) -> list[RunRecord]:
        return [r for r in self.records if r.state == FAILED]

    @property
    def status(self) -> str:
        if self.baseline:
            return "reference"
        done, total = len(self.metrics), self.total
        if total and done == total:
            return "done"
        if self.failed:
            return "failed" if done == 0 else "partial"
        if any(r.state == ELSEWHERE for r in self.records) and done == 0:
            return "other shard"
        return "not run" if done == 0 else "partial"

    def seeds_cell(self) -> str:
        if self.baseline:
            return "–"
        text = f"{len(self.metrics)}/{self.total}"
        if self.failed:
            text += f" · {len(self.failed)} failed"
        elif self.status in ("not run", "other shard"):
            text += f" · {self.status}"
        return text

    def error(self) -> str:
        return "; ".join(f"seed {r.seed}: {r.error}" for r in self.failed)


def by_key(records: Sequence[RunRecord]) -> dict[str, RunRecord]:
    return {r.key: r for r in records}


def combo_targets(plan: Plan, records: Sequence[RunRecord]) -> dict[tuple[str, str], list[PerTarget]]:
    """(encoder, decoder) → each finished seed's ``per_target.npz`` (``None`` where it has none), as
    :func:`combo_results` orders them."""
    recs = by_key(records)
    out: dict[tuple[str, str], list[PerTarget]] = {}
    for run in plan.runs:
        rec = recs.get(run.key)
        if rec is not None and rec.state == DONE and rec.metrics:
            per = load_per_target(Path(rec.run_dir) / PER_TARGET) if rec.run_dir else None
            out.setdefault(run.combo, []).append(per)
    return out


def combo_results(plan: Plan, records: Sequence[RunRecord]) -> dict[tuple[str, str], list[dict[str, float]]]:
    """(encoder, decoder) → the metrics of each finished seed, in seed order."""
    recs = by_key(records)
    out: dict[tuple[str, str], list[dict[str, float]]] = {}
    for run in plan.runs:
        rec = recs.get(run.key)
        if rec is not None and rec.state == DONE and rec.metrics:
            out.setdefault(run.combo, []).append(rec.metrics)
    return out


def baseline_metrics(plan: Plan, records: Sequence[RunRecord]) -> dict[str, float] | None:
    """The constant-velocity baseline on the test split (the same for every run: take the first)."""
    recs = by_key(records)
    for run in plan.runs:
        rec = recs.get(run.key)
        if rec is not None and rec.state == DONE and rec.constant_velocity:
            return rec.constant_velocity
    return None


@dataclass(frozen=True)
class Choice:
    """A row that chooses its decoder on the model-selection split: what it chose, and from what."""

    row: Row
    chosen: str
    #: each candidate's mean over finished seeds of its best validation metric (None: none finished)
    scores: dict[str, float | None]

    def text(self) -> str:
        parts = ", ".join(
            f"{d} {v:.{DIGITS}f}" if v is not None else f"{d} –" for d, v in self.scores.items()
        )
        return (
            f"{self.row.label}: `{self.chosen}`, the lowest mean best validation {SELECT_METRIC} on the "
            f"model-selection split of {parts} (the test split plays no part in the choice)"
        )


def choose_decoder(plan: Plan, row: Row, records: Sequence[RunRecord]) -> Choice:
    """The candidate of a ``choose`` row whose finished seeds have the lowest mean best validation metric
    (each run's best epoch on the model-selection split, from its ``log.jsonl``)."""
    recs = by_key(records)
    scores: dict[str, float | None] = {}
    for encoder, decoder in row.candidates:
        best = []
        for run in plan.runs_of((encoder, decoder)):
            rec = recs.get(run.key)
            if rec is not None and rec.state == DONE and rec.run_dir:
                conv = read_convergence(rec.run_dir)
                if conv is not None and math.isfinite(conv.best):
                    best.append(conv.best)
        scores[decoder] = sum(best) / len(best) if best else None
    finished = {d: v for d, v in scores.items() if v is not None}
    return Choice(row, min(finished, key=finished.__getitem__) if finished else row.decoder, scores)


def table_results(
    plan: Plan,
    table: Table,
    records: Sequence[RunRecord],
    targets: dict[tuple[str, str], list[PerTarget]],
) -> list[RowResult]:
    """The table's rows with their finished seeds; ``targets`` is :func:`combo_targets` (loaded once for
    every table)."""
    recs = by_key(records)
    rows = []
    for row in table.rows:
        if row.choose:
            row = dataclasses.replace(row, decoder=choose_decoder(plan, row, records).chosen)
        mine = [recs[r.key] for r in plan.runs_of(row.combo) if r.key in recs]
        done = [r for r in mine if r.state == DONE and r.metrics]
        per = list(targets.get(row.combo, ()))  # the same runs in the same order as ``done``
        rows.append(RowResult(row, [r.metrics for r in done], mine, per_target=per))
    if table.baseline:
        base = baseline_metrics(plan, records)
        if base is not None:
            rows.append(RowResult(Row(BASELINE_LABEL, "–", "–"), [base], [], baseline=True))
    return rows
