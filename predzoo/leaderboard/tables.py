"""A table's rows as Markdown and CSV, and each row against the full model.

A Markdown cell is ``mean ± h`` over the finished seeds, h the half-width of the 95 % Student-t
interval (just the mean for one seed), then the paper's value in brackets where the row has one; the
best value of each column is **bold** (lowest, except the diversity columns, where the highest is). CSV
carries full precision: ``<metric>`` (mean), ``<metric>_std`` and ``<metric>_ci95`` (blank for one seed)
and ``<metric>_paper``. Every row is also compared with the full model (``gat2`` + ``pgp``) by the paired
interval of :mod:`~predzoo.leaderboard.stats` (seeds and paired test targets), and where the paper has
both values the verdict says whether the paper's sign of the difference holds on this data.
"""

from __future__ import annotations

import csv
import io
import math
from collections.abc import Sequence
from typing import Any

from predzoo.evaluation.metrics import summarize
from predzoo.leaderboard.findings import compare
from predzoo.leaderboard.plan import FULL_MODEL, HIGHER_IS_BETTER, Table
from predzoo.leaderboard.results import DIGITS, RowResult, fmt_number
from predzoo.leaderboard.stats import (
    HOLDS,
    INCONCLUSIVE,
    PerTarget,
    adjusted_p_values,
    decidable,
    holm,
    paper_claim,
    verdict,
)


def _paper(x: float) -> str:
    """The paper's value as the paper prints it: two decimals (more only where the value has them)."""
    return f"{x:.2f}" if abs(x * 100 - round(x * 100)) < 1e-9 else f"{x:g}"


def best_values(table: Table, rows: Sequence[RowResult]) -> dict[str, str]:
    """Per column, the displayed mean of the best row (bold wherever a row shows that value)."""
    best: dict[str, str] = {}
    for m in table.metrics:
        values = [
            float(fmt_number(s[m][0]))
            for r in rows
            if not r.baseline and r.metrics and (s := summarize({"x": r.metrics})["x"]) and m in s
        ]
        if values:
            best[m] = fmt_number(max(values) if m in HIGHER_IS_BETTER else min(values))
    return best


def markdown_table(table: Table, rows: Sequence[RowResult]) -> str:
    best = best_values(table, rows)
    header = ["Model", "Encoder", "Decoder", *table.metrics, "Seeds"]
    lines = [
        "| " + " | ".join(header) + " |",
        "|" + "|".join([":---"] * 3 + ["---:"] * len(table.metrics) + [":---"]) + "|",
    ]
    for r in rows:
        stats = summarize({"x": r.metrics})["x"] if r.metrics else None
        cells = [r.row.label, r.row.encoder, r.row.decoder]
        for m in table.metrics:
            if stats is None or m not in stats:
                cell = "–"
            else:
                mean, _, n = stats[m]
                shown = fmt_number(mean)
                cell = f"**{shown}**" if best.get(m) == shown and not r.baseline else shown
                if n > 1 and (half := r.half_width(m)) is not None:
                    cell += f" ± {fmt_number(half)}"
            if m in r.row.paper:
                cell += f" [{_paper(r.row.paper[m])}]"
            cells.append(cell)
        cells.append(r.seeds_cell())
        lines.append("| " + " | ".join(cells) + " |")
    return "\n".join(lines)


def csv_table(table: Table, rows: Sequence[RowResult]) -> str:
    buf = io.StringIO()
    writer = csv.writer(buf, lineterminator="\n")
    head = ["table", "label", "encoder", "decoder", "status", "seeds_done", "seeds_total"]
    for m in table.metrics:
        head += [m, f"{m}_std", f"{m}_ci95", f"{m}_paper"]
    writer.writerow([*head, "error"])
    for r in rows:
        stats = summarize({"x": r.metrics})["x"] if r.metrics else None
        line: list[Any] = [
            table.name,
            r.row.label,
            r.row.encoder,
            r.row.decoder,
            r.status,
            len(r.metrics),
            r.total,
        ]
        for m in table.metrics:
            mean, std, n = stats[m] if stats and m in stats else (None, None, 0)
            half = r.half_width(m) if n > 1 else None
            line += [
                repr(mean) if mean is not None else "",
                repr(std) if n > 1 else "",
                repr(half) if half is not None else "",
                repr(r.row.paper[m]) if m in r.row.paper else "",
            ]
        writer.writerow([*line, r.error()])
    return buf.getvalue()


#: how a difference cell marks the verdict on the paper's sign
MARKS = {HOLDS: "✓", "contradicted": "✗", INCONCLUSIVE: "?"}


def comparisons(
    table: Table,
    rows: Sequence[RowResult],
    results: dict[tuple[str, str], list[dict[str, float]]],
    targets: dict[tuple[str, str], list[PerTarget]],
) -> list[dict[str, Any]]:
    """Each measured row minus the full model (:data:`~predzoo.leaderboard.plan.FULL_MODEL`), per metric.

    Per metric: the estimate and unadjusted 95 % interval
    (:func:`~predzoo.leaderboard.stats.paired_interval`, seeds and scene-clustered paired targets), its
    design effect, the seeds, targets and scenes it used, the paper's difference, and, where that
    difference is a claim (:func:`~predzoo.leaderboard.stats.paper_claim`), the Holm-adjusted interval
    over the table's claims and the verdict on the paper's sign from it.
    """
    full = next((r for r in rows if not r.baseline and r.row.combo == FULL_MODEL and r.metrics), None)
    if full is None:
        return []
    out, claimed = [], []
    for r in rows:
        if r.baseline or not r.metrics or r.row.combo == FULL_MODEL:
            continue
        cells: dict[str, Any] = {}
        for m in table.metrics:
            if not any(m in x for x in r.metrics) or not any(m in x for x in full.metrics):
                continue
            d = compare(results, targets, r.row.combo, FULL_MODEL, m)
            p_row, p_full = r.row.paper.get(m), full.row.paper.get(m)
            paper = None if p_row is None or p_full is None else p_row - p_full
            estimate, low, high = d.bounds()
            cells[m] = {
                "estimate": estimate,
                "low": low,
                "high": high,
                "seeds": list(d.seeds),
                "targets": d.targets,
                "scenes": d.clusters,
                "dropped": d.dropped,
                "design_effect": d.design_effect if math.isfinite(d.design_effect) else None,
                "p": d.p_value(),
                "paper": paper,
                "claim": paper_claim(paper) != 0,
                "verdict": None,
            }
            if expected := paper_claim(paper):
                claimed.append((cells[m], d, expected))
        out.append(
            {"label": r.row.label, "encoder": r.row.encoder, "decoder": r.row.decoder, "metrics": cells}
        )
    adjusted = holm([d for _, d, _ in claimed])
    for (cell, raw, expected), adj, p_adj in zip(
        claimed, adjusted, adjusted_p_values([d for _, d, _ in claimed]), strict=True
    ):
        _, low, high = adj.bounds()
        cell.update(
            adjusted_low=low,
            adjusted_high=high,
            adjusted_level=adj.level,
            p_adjusted=p_adj,
            family=sum(decidable(d) for _, d, _ in claimed),
            raw_verdict=verdict(raw, expected),
            verdict=verdict(adj, expected),
        )
    return out


def comparison_markdown(table: Table, comps: Sequence[dict[str, Any]]) -> str:
    header = ["Model", *table.metrics]
    lines = ["| " + " | ".join(header) + " |", "|" + "|".join([":---"] + ["---:"] * len(table.metrics)) + "|"]
    for c in comps:
        cells = [c["label"]]
        for m in table.metrics:
            x = c["metrics"].get(m)
            if x is None or x["estimate"] is None:
                cells.append("–")
                continue
            low, high = (x["adjusted_low"], x["adjusted_high"]) if x["verdict"] else (x["low"], x["high"])
            cell = f"{x['estimate']:+.{DIGITS}f} " + (
                "[no interval]" if low is None or high is None else f"[{low:+.{DIGITS}f}, {high:+.{DIGITS}f}]"
            )
            if x["verdict"]:
                cell += f" {MARKS[x['verdict']]} ({x['paper']:+.2f})"
            elif x["paper"] is not None:
                cell += f" · ({x['paper']:+.2f})"
            cells.append(cell)
        lines.append("| " + " | ".join(cells) + " |")
    return "\n".join(lines)
