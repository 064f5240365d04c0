"""The leaderboard's report: every table as Markdown and CSV, bar charts, the findings, the runs.

Written into ``--out``::

    leaderboard.md            every table, the paper's findings checked, failed runs, every run
    tables/<table>.md|.csv    one file each per table (no paths or timings, so shards merge to the same bytes)
    plots/<table>.png         bar charts of each table's columns (95 % intervals over seeds as error bars)
    plots/<table>-vs-full.png each row's difference from the full model, with its 95 % interval
    plots/learning-curves.png every run's validation curve; plots/curves/<run>.png one run per decoder
    findings.json             the findings, machine-readable
    comparisons.json          each row minus the full model, per metric: estimate, interval, verdict
    runs.json                 the plan, every run's record and the command lines (the runner writes it too)

The rows come from :mod:`~predzoo.leaderboard.results`, their Markdown and CSV and the comparisons with
the full model from :mod:`~predzoo.leaderboard.tables`; this module lays them out with the findings, the
convergence of every run and the method paragraph.
"""

from __future__ import annotations

import dataclasses
import math
from collections.abc import Mapping, Sequence
from pathlib import Path
from typing import Any

from predzoo import __version__
from predzoo.leaderboard.convergence import FLAT, LAST_SHARE, read_convergence, relative_spread, sweep_time
from predzoo.leaderboard.findings import Finding, findings
from predzoo.leaderboard.plan import FULL_MODEL, HIGHER_IS_BETTER, Plan, Table
from predzoo.leaderboard.results import (
    RowResult,
    by_key,
    choose_decoder,
    combo_results,
    combo_targets,
    fmt_number,
    table_results,
)
from predzoo.leaderboard.runner import (
    DONE,
    FAILED,
    RUNS_JSON,
    STATES,
    RunRecord,
    hms,
    read_recorded,
    write_runs_json,
)
from predzoo.leaderboard.stats import MIN_SEEDS, PAPER_ROUNDING
from predzoo.leaderboard.tables import comparison_markdown, comparisons, csv_table, markdown_table
from predzoo.leaderboard.worker import write_json
from predzoo.registry import get_dataset_cls
from predzoo.run_config import RunConfig
from predzoo.training.trainer import SELECT_METRIC


def _settings(plan: Plan, shards: Sequence[str]) -> list[str]:
    d = plan.data
    data = f"`{d.dataroot}` ({d.version}; train `{d.train}`, model selection `{d.select}`, test `{d.test}`)"
    if d.preset:
        data = f"SUMO-town `{d.preset}`: {data}"
    if (tag := get_dataset_cls(d.dataset).key_tag()) is not None:
        data = f"{tag} {data}"
    over = ", ".join(f"{k}={v}" for k, v in sorted(plan.overrides.items()))
    configs = [r.config for r in plan.runs if r.config is not None]
    schedule = f" ({RunConfig.from_dict(configs[0]).schedule_summary()})" if configs else ""
    lines = [
        f"- data: {data}",
        f"- budget: `{plan.budget}`" + (f" with {over}" if over else "") + schedule,
        f"- seeds: {', '.join(map(str, plan.seeds))}",
        f"- device: {plan.device}; predzoo {__version__}",
    ]
    if shards != ["1/1"]:
        lines.append(f"- shards: {', '.join(shards)}")
    return lines


def write_report(
    plan: Plan,
    records: Sequence[RunRecord],
    out: Path,
    shards: Sequence[str] = ("1/1",),
    plots: bool = True,
    commands: Sequence[str] = (),
    machines: Sequence[str] = (),
) -> dict[str, Path]:
    """Write every output file (see the module docstring); returns them by name.

    :param commands: the command lines that worked on this sweep now; the report lists them after those
        ``runs.json`` already records (earlier sittings, or the shards of a ``--merge``).
    :param machines: where this sitting's runs trained (:func:`predzoo.machine.describe`), likewise.
    """
    out = Path(out)
    before = read_recorded(out / RUNS_JSON)
    commands = list(dict.fromkeys([*before["commands"], *commands]))
    machines = list(dict.fromkeys([*before["machines"], *machines]))
    (out / "tables").mkdir(parents=True, exist_ok=True)
    written: dict[str, Path] = {}
    sections = []
    results, targets = combo_results(plan, records), combo_targets(plan, records)
    all_comparisons: dict[str, list[dict[str, Any]]] = {}
    for table in plan.tables:
        rows = table_results(plan, table, records, targets)
        comps = comparisons(table, rows, results, targets)
        if comps:
            all_comparisons[table.name] = comps
        choices = [choose_decoder(plan, r, records).text() for r in table.rows if r.choose]
        sections.append(_table_section(table, rows, comps, out, plots, written, choices))
    write_json(out / "comparisons.json", {"full_model": list(FULL_MODEL), "tables": all_comparisons})
    written["comparisons.json"] = out / "comparisons.json"

    plugins = {r.decoder: r.provenance.get("decoder", {}).get("name", r.decoder) for r in plan.runs}
    found = findings(results, plugins, targets)
    write_json(out / "findings.json", {"findings": [dataclasses.asdict(f) for f in found]})
    written["findings.json"] = out / "findings.json"

    parts = [
        "# predzoo leaderboard",
        "",
        *_settings(plan, list(shards)),
        *_sweep_lines(records, commands, machines),
        "",
        _cells_legend(),
        "",
        *sections,
        "## The paper's findings on this data",
        "",
        *(_finding_line(f) for f in found),
        "",
        *intervals_section(found, _scenes_compared(all_comparisons)),
    ]
    parts += convergence_section(plan, records, out, plots, written)
    if plan.data.preset:
        parts += [SUMO_TOWN_CAVEATS, ""]
    parts += _failed_runs(records)
    parts += _runs_table(records, out)
    (out / "leaderboard.md").write_text("\n".join(parts) + "\n")
    written["leaderboard.md"] = out / "leaderboard.md"
    write_runs_json(out / RUNS_JSON, plan, list(records), list(shards), commands, machines)
    written[RUNS_JSON] = out / RUNS_JSON
    return written


def _table_section(
    table: Table,
    rows: Sequence[RowResult],
    comps: Sequence[dict[str, Any]],
    out: Path,
    plots: bool,
    written: dict[str, Path],
    choices: Sequence[str] = (),
) -> str:
    """Write one table's Markdown and CSV files (and its charts); returns its section of the report."""
    md, text = markdown_table(table, rows), csv_table(table, rows)
    if choices:
        md += "\n\nChosen on the model-selection split: " + "; ".join(choices) + "."
    (out / "tables" / f"{table.name}.md").write_text(f"### {table.title}\n\n{md}\n")
    (out / "tables" / f"{table.name}.csv").write_text(text)
    written[f"{table.name}.md"] = out / "tables" / f"{table.name}.md"
    written[f"{table.name}.csv"] = out / "tables" / f"{table.name}.csv"
    section = f"## {table.title}\n\n{md}\n"
    shown = {(r.row.label if not r.baseline else "constant velocity"): r for r in rows if r.metrics}
    if plots and shown:
        section += _metric_bars(table, shown, out, written)
    if comps:
        full = " + ".join(FULL_MODEL)
        family = max((x.get("family", 0) for c in comps for x in c["metrics"].values()), default=0)
        section += (
            f"\nDifference from the full model ({full}), row − full: mean and interval over seeds and "
            "paired test targets clustered by scene. ✓ / ✗ / ?: the paper's sign of the difference (in "
            "brackets) holds / is contradicted / is inconclusive here (inconclusive whenever a row has "
            f"fewer than {MIN_SEEDS} seeds); the {family} claimed cells that can be decided are one Holm "
            "family, their intervals adjusted (each excludes zero exactly when Holm rejects at family-wise "
            "5 %; each cell's level in comparisons.json, beside its unadjusted interval). · (bracketed): "
            f"the paper's difference is within one unit of its last printed digit "
            f"(±{PAPER_ROUNDING:.2f}), so no claim: the unadjusted 95 % interval is shown and not judged.\n\n"
            f"{comparison_markdown(table, comps)}\n"
        )
        if plots:
            section += _difference_plot(table, comps, out, written)
    return section


def _metric_bars(table: Table, shown: dict[str, RowResult], out: Path, written: dict[str, Path]) -> str:
    """Bar charts of the table's columns, with each row's cell interval (seeds and scenes) as error bars."""
    from predzoo.plots import plot_metrics_bars

    errors = {
        label: {m: h for m in table.metrics if (h := r.half_width(m)) is not None}
        for label, r in shown.items()
    }
    png = plot_metrics_bars(
        {label: r.metrics for label, r in shown.items()},
        table.metrics,
        out / "plots" / f"{table.name}.png",
        title=table.title,
        errors=errors,
    )
    written[f"{table.name}.png"] = png
    return f"\n![{table.caption}](plots/{table.name}.png)\n"


def _difference_plot(
    table: Table, comps: Sequence[dict[str, Any]], out: Path, written: dict[str, Path]
) -> str:
    """Each row's difference from the full model with its interval, and the paper's difference."""
    from predzoo.plots import plot_differences

    full = " + ".join(FULL_MODEL)
    png = plot_differences(
        {
            c["label"]: {m: (x["estimate"], x["low"], x["high"], x["paper"]) for m, x in c["metrics"].items()}
            for c in comps
        },
        table.metrics,
        out / "plots" / f"{table.name}-vs-full.png",
        title=f"{table.title}: row − {full} (unadjusted 95 % intervals; x: the paper's difference)",
    )
    written[f"{table.name}-vs-full.png"] = png
    return f"\n![difference from the full model](plots/{table.name}-vs-full.png)\n"


def _sweep_lines(records: Sequence[RunRecord], commands: list[str], machines: list[str]) -> list[str]:
    """The header's list items on the runs: their states, worker and wall time, commands and machines."""
    counts: dict[str, int] = {}
    for r in records:
        counts[r.state] = counts.get(r.state, 0) + 1
    reused = sum(1 for r in records if r.state == DONE and r.reused)
    total = sum(r.wall_s or 0.0 for r in records)
    clock = sweep_time([r.run_dir for r in records if r.run_dir])
    parts = [
        f"- runs: {', '.join(f'{counts[s]} {s}' for s in STATES if counts.get(s))}"
        + (f" ({reused} finished earlier, reused)" if reused else "")
        + f"; worker time {hms(total)}",
    ]
    if clock is not None:
        parts.append(
            f"- wall time: {hms(clock.wall_s)} with at least one run training, over every sitting "
            f"of the sweep ({clock.runs} of {len(records)} runs timed)"
        )
    for name, items, shown in (("command", commands, "`{}`"), ("machine", machines, "{}")):
        if len(items) == 1:
            parts.append(f"- {name}: {shown.format(items[0])}")
        elif items:
            parts += [f"- {name}s:", *(f"  - {shown.format(c)}" for c in items)]
    return parts


def _cells_legend() -> str:
    return (
        "Cells: mean over the finished seeds ± the half-width of its 95 % interval (training noise over "
        "seeds and test sampling over scenes, see *How the intervals are computed*), [the paper's value]; "
        f"**bold**: the best of the column "
        f"(lowest; highest for {', '.join(sorted(HIGHER_IS_BETTER))}). The paper's values are on nuScenes "
        "with its full schedule: on other data or budgets compare orderings, not values."
    )


def _failed_runs(records: Sequence[RunRecord]) -> list[str]:
    failed = [r for r in records if r.state == FAILED]
    if not failed:
        return []
    return ["## Failed runs", "", *(f"- `{r.name}`: {r.error}" for r in failed), ""]


def _runs_table(records: Sequence[RunRecord], out: Path) -> list[str]:
    lines = [
        "## Runs",
        "",
        "| run | state | worker time | attempts | config digest | folder |",
        "|:---|:---|---:|---:|:---|:---|",
    ]
    for r in records:
        folder = f"`{_shown(r.run_dir, out)}`" if r.run_dir else "–"
        lines.append(
            f"| {r.name} | {r.state}{' (earlier)' if r.reused else ''} | {hms(r.wall_s)} | {r.attempts} "
            f"| {r.digest or '–'} | {folder} |"
        )
    return lines


def _shown(path: str, out: Path) -> str:
    """``path`` relative to the report's folder where it lies inside it (so a copied report's folder
    names still make sense), else as it is."""
    try:
        return str(Path(path).resolve().relative_to(Path(out).resolve()))
    except ValueError:
        return str(path)


def convergence_section(
    plan: Plan, records: Sequence[RunRecord], out: Path, plots: bool, written: dict[str, Path]
) -> list[str]:
    """Markdown lines: per model, the selected epochs and whether the validation curve flattened
    (:mod:`~predzoo.leaderboard.convergence`), the curves of every seed, and one run of each decoder
    trained with the full model's encoder in full (losses and every validation metric)."""
    recs = by_key(records)
    per_combo: dict[tuple[str, str], list[tuple[RunRecord, Any]]] = {}
    for run in plan.runs:
        rec = recs.get(run.key)
        conv = read_convergence(rec.run_dir) if rec and rec.state == DONE and rec.run_dir else None
        if conv is not None:
            per_combo.setdefault(run.combo, []).append((rec, conv))
    if not per_combo:
        return []
    metric = SELECT_METRIC
    lines = [
        "## Training: did every run converge?",
        "",
        f"Per model: the epoch (of all its epochs) at which each seed's checkpoint was selected, by the "
        f"lowest validation {metric} on the model-selection split; that best {metric}, averaged over the "
        f"seeds; how much it still improved over the last {LAST_SHARE:.0%} of the epochs, relative "
        f"to it (the largest over the seeds; a curve had flattened below {FLAT:.0%}); and, to weigh that "
        "gain against, how far apart the seeds' best values are (max − min, relative to the mean).",
        "",
        f"| Model | selected epoch | best validation {metric} (mean) | gain in the last "
        f"{LAST_SHARE:.0%} | flattened | spread between seeds |",
        "|:---|:---|---:|---:|:---|---:|",
    ]
    for (enc, dec), runs in per_combo.items():
        convs = [c for _, c in runs]
        gains = [c.last_fifth_gain for c in convs if math.isfinite(c.last_fifth_gain)]
        best = sum(c.best for c in convs) / len(convs)
        epochs = ", ".join(f"{c.best_epoch + 1}/{len(c.curve)}" for c in convs)
        gain = f"{max(gains):.1%}" if gains else "–"
        flat = f"{sum(c.flat for c in convs)}/{len(gains)}" if gains else "–"
        apart = relative_spread([c.best for c in convs])
        spread = "–" if apart is None else f"{apart:.1%}"
        lines.append(f"| {enc} + {dec} | {epochs} | {fmt_number(best)} | {gain} | {flat} | {spread} |")
    lines.append("")
    if not plots:
        return lines
    from predzoo.plots import plot_validation_curves

    curves = {
        f"{enc} + {dec}": [(rec.seed, c.curve, c.finetune_start, c.best_epoch) for rec, c in runs]
        for (enc, dec), runs in per_combo.items()
    }
    png = plot_validation_curves(curves, out / "plots" / "learning-curves.png", metric)
    written["learning-curves.png"] = png
    lines += [f"![validation {metric} per epoch, every run](plots/learning-curves.png)", ""]
    shown = {}
    for (enc, dec), runs in per_combo.items():  # each decoder's first logged run with the full encoder
        if enc == FULL_MODEL[0] and dec not in shown:
            shown[dec] = runs[0][0]
    copied = []
    for rec in shown.values():
        src = Path(rec.run_dir) / "curves.png"
        if src.is_file():
            dst = out / "plots" / "curves" / f"{rec.name}.png"
            dst.parent.mkdir(parents=True, exist_ok=True)
            dst.write_bytes(src.read_bytes())
            written[f"curves/{rec.name}.png"] = dst
            copied.append(f"![{rec.name}](plots/curves/{rec.name}.png)")
    if copied:
        lines += [
            f"Training losses and validation metrics per epoch of one run per decoder (with the "
            f"{FULL_MODEL[0]} encoder, its first finished seed):",
            "",
            *copied,
            "",
        ]
    return lines


#: what a leaderboard on SUMO-town data can and cannot say, printed under its report
SUMO_TOWN_CAVEATS = """## What SUMO-town can and cannot show

SUMO-town is simulated traffic written in nuScenes' format (docs/sumo-town.md): synthetic towns whose
vehicles and pedestrians follow SUMO's car-following, lane-change and walking models, positions without
perception noise, and a few thousand training targets (3,498 in `quick`) against nuScenes' 32,186. What it
can show: whether each component *works* as the paper describes (a row that cannot learn its part, a
decoder whose modes collapse, an ablation whose direction is reversed even here), and orderings between
rows that differ by more than their intervals. What it cannot show: the paper's values, or differences
of the size of the paper's encoder rows (0.01–0.03 m of minADE_10), which are far below the spread
between seeds on a few thousand targets. Off-road rates are stricter than on nuScenes: SUMO-town's
drivable area is its roads' lanes and its junctions, with no shoulder or wider road surface around them.
A verdict of "holds" or "contradicted" speaks for this data and this training budget only."""


#: the method paragraph of every report: what a reviewer needs to check an interval by hand
INTERVALS_METHOD = f"""## How the intervals are computed

Every interval adds two variances. *Training noise*: the spread of each row's seed means, s² / S per row
(seed s of one row and seed s of another are unrelated models). *Test sampling*: the variance of the mean
of the per-target values over the test targets — for a difference, of the paired difference of the two
rows' seed-averaged values, target by target, so the spread between easy and hard targets cancels.
Targets of one scene share its traffic and map, and one agent is a target at many times, so the test term
is cluster-robust over scenes: G/(G−1) · Σ_g (Σ_(t in scene g) (d_t − d̄))² / N² for N targets in G
scenes, with G − 1 degrees of freedom; its ratio to the i.i.d. term var(d)/N is the *design effect*. The
interval is Student-t with the Welch–Satterthwaite degrees of freedom of the sum. With few scenes of
unequal size this (CR1) interval covers less than 95 % (about 87 % with 12 scenes of 20 to 925 targets in
simulation; about 95 % with 120). A verdict needs {MIN_SEEDS} seeds a row. The paper prints two decimals
from one run without an interval, so a paper difference of at most {PAPER_ROUNDING:.2f} (one unit of its
last digit, which may stand for almost no difference) is not taken as a claim and is not judged.
Families: each table's claimed cells, and each finding's comparisons, are Holm–Bonferroni families:
sorted by p-value, the i-th of m is rejected at 5 % / (m − i + 1) while every earlier one was, which keeps
the chance of rejecting any true "no difference" in the family at 5 %. Each adjusted interval is its
step's interval, so it excludes zero exactly when Holm rejects (these are not simultaneous intervals);
comparisons with a one-seed row are outside the family and keep their unadjusted interval. Families are
per table: a comparison that two tables share is judged in each. The findings are claims of the paper's
text, so their comparisons are judged even where its tables differ only within rounding.
Some comparisons decide nothing and have no interval: a row with one seed (nothing measures its training
noise), a model whose error is infinite on a target (every mode non-finite there), a test split of one
scene, or no spread at all. A target whose value is NaN in any seed of either row is left out of that
comparison (`dropped` counts them). Where some seed of either row has no per-target values, the
comparison falls back to the seed means and has no test term, which errs narrow; where the per-target
files record no scenes, targets count as independent (`scenes` = 0). The seed-by-target part of the noise
sits in both terms, which errs wide.
`comparisons.json` holds, per cell, the unadjusted interval, p-value, design effect and scenes, and the
adjusted interval, level, p-value and verdict; `findings.json` holds each finding's adjusted and
unadjusted intervals and design effects."""


def _scenes_compared(comps: Mapping[str, Sequence[dict[str, Any]]]) -> int:
    """The most test scenes any table comparison was clustered by (0: none known)."""
    return max(
        (c["scenes"] or 0 for rows in comps.values() for row in rows for c in row["metrics"].values()),
        default=0,
    )


#: below this many test scenes the CR1 intervals cover clearly less than 95 % (see the method paragraph)
FEW_SCENES = 30


def intervals_section(found: Sequence[Finding], scenes: int = 0) -> list[str]:
    """The method paragraph, a warning where the test split has few scenes, then the design effect of
    each finding's comparisons (how much the scene clustering widened them), where the runs' files know
    their scenes."""
    lines = [INTERVALS_METHOD, ""]
    if 0 < scenes < FEW_SCENES:
        lines += [
            f"**Few scenes.** These comparisons cluster {scenes} test scenes: with so few, the intervals"
            " above cover less than 95 % and the Holm families' error rate is above 5 %; read the verdicts"
            " as weaker than they are printed.",
            "",
        ]
    effects = [(f.id, k, v) for f in found for k, v in f.design_effects.items() if v is not None]
    if effects:
        lines += [
            "Design effect (scene-clustered / i.i.d. variance of the test term) of the findings' comparisons:",
            "",
            *(f"- {fid}: {key}: {value:.1f}" for fid, key, value in effects),
            "",
        ]
    else:
        lines += [
            "No design effect to show: no finding was measured, the per-target files record no scenes, or "
            "the test split is one scene.",
            "",
        ]
    return lines


def _finding_line(f: Finding) -> str:
    return f"- **{f.status}** — {f.claim}: {f.detail}"
