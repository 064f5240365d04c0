"""``predzoo leaderboard``: a tiny leaderboard on the fixture, failures, a kill and resume, shards, findings.

Every run here is tiny (48 training samples, one epoch, 40 traversal samples); the end-to-end leaderboard
runs once per module and the tests read its output.
"""

from __future__ import annotations

import csv
import importlib.util
import io
import json
import os
import re
import shutil
import signal
import socket
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
import pytest
import torch
from rich.console import Console

from predzoo.cli import main
from predzoo.errors import PredzooError
from predzoo.evaluation.metrics import METRIC_ORDER
from predzoo.evaluation.per_target import PerTargetValues
from predzoo.leaderboard import (
    DataSpec,
    RunRecord,
    build_plan,
    findings,
    merge,
    parse_shard,
    prepare_caches,
    run_leaderboard,
    write_report,
)
from predzoo.leaderboard.findings import CONTRADICTED, HOLDS, INCONCLUSIVE, NOT_MEASURED
from predzoo.leaderboard.plan import (
    COMPARISON_TABLE,
    DIVERSITY_METRICS,
    MAIN_METRICS,
    with_plugin_decoders,
)
from predzoo.leaderboard.runner import DONE
from predzoo.leaderboard.view import LeaderboardView
from predzoo.leaderboard_rows import LeaderboardRow
from predzoo.machine import describe
from predzoo.registry import load_presets
from predzoo.run_config import RunConfig
from predzoo.synth.fixture import VERSION

ROOT = Path(__file__).resolve().parents[2]
TINY = {
    "pretrain_epochs": 1,
    "finetune_epochs": 0,
    "train_samples": 40,
    "eval_samples": 40,
    "train_limit": 48,
    "val_limit": 32,
    "batch_size": 16,
}
SPLITS = ("mini_train", "mini_val", "mini_val")
REGISTRY = """
[encoder.suc]
proximal_edges = false
agent_attention = false
graph_layer = "none"
num_layers = 1

[encoder.gat2]
graph_layer = "gat"
num_layers = 2

[decoder.pgp]
train_samples = 40
eval_samples = 40

[decoder.lv_only]
train_samples = 40
eval_samples = 40

[decoder.broken]
description = "MTP predicting 6 points of a 12-point future: fails in its first training step"
plugin = "mtp"
future_steps = 6

[leaderboard.encoder_ablation]
caption = "Encoder ablations"
source = "Table 2"
metrics = ["minADE_5", "minADE_10", "MissRate_2_5", "MissRate_2_10", "OffRoadRate"]
rows = [
    { encoder = "suc", decoder = "pgp", label = "E_suc", paper = { minADE_5 = 1.35, minADE_10 = 1.03 } },
    { encoder = "gat2", decoder = "pgp", label = "+ GAT x 2", paper = { minADE_5 = 1.31, minADE_10 = 1.02 } },
]

[leaderboard.decoder_ablation]
caption = "Decoder ablations"
source = "Table 3"
metrics = ["minADE_5", "minADE_10", "MissRate_2_5", "MissRate_2_10", "OffRoadRate", "lanes_10", "var_speed_10"]
rows = [
    { encoder = "gat2", decoder = "lv_only", label = "LV only" },
    { encoder = "gat2", decoder = "pgp", label = "Traversals + LV", paper = { OffRoadRate = 0.03 } },
    { encoder = "gat2", decoder = "broken", label = "Broken MTP" },
]
"""
#: a plugin row naming a decoder nobody registered: fails when the plan is built, never reaches a worker.
UNKNOWN = LeaderboardRow(table="decoder_ablation", encoder="gat2", decoder="nosuch", label="Unknown decoder")


@pytest.fixture(scope="module")
def env(tmp_path_factory):
    """Caches under a private PREDZOO_HOME, built-in plugins only (workers use --cpus-per-run threads: 1)."""
    home = tmp_path_factory.mktemp("home")
    with pytest.MonkeyPatch.context() as mp:
        mp.setenv("PREDZOO_HOME", str(home))
        mp.setenv("PREDZOO_DISABLE_PLUGIN_AUTOLOAD", "1")
        yield home


@pytest.fixture(scope="module")
def registry(tmp_path_factory):
    path = tmp_path_factory.mktemp("registry") / "registry.toml"
    path.write_text(REGISTRY)
    return path


@pytest.fixture(scope="module")
def data(fixture_root):
    return DataSpec(str(fixture_root.resolve()), VERSION, *SPLITS)


@pytest.fixture(scope="module")
def caches(env, data):
    return prepare_caches(data)


def tiny_plan(data, registry, **kw):
    return build_plan(
        data,
        tables=["encoder", "decoder"],
        budget="tiny",
        overrides=TINY,
        registry=registry,
        extra_rows=[UNKNOWN],
        **kw,
    )


def quiet() -> Console:
    return Console(file=io.StringIO(), width=120)


@pytest.fixture(scope="module")
def full(tmp_path_factory, data, registry, caches):
    """The whole tiny leaderboard, unsharded, two runs at a time."""
    out = tmp_path_factory.mktemp("lb") / "full"
    plan = tiny_plan(data, registry)
    t0 = time.perf_counter()
    records = run_leaderboard(plan, out, jobs=2, caches=caches, console=quiet(), live=False)
    write_report(plan, records, out)
    return plan, records, out, time.perf_counter() - t0


def run_metrics(out: Path, name: str) -> dict[str, float]:
    (run_dir,) = (out / "runs").glob(f"{name}-*")
    return json.loads((run_dir / "metrics.json").read_text())["metrics"]


def md_rows(path: Path) -> list[dict[str, str]]:
    return md_rows_of(path.read_text())


def md_rows_of(text: str) -> list[dict[str, str]]:
    """The rows of the first Markdown table in ``text``, as header → cell."""
    lines = [ln for ln in text.splitlines() if ln.startswith("|")]
    cells = [[c.strip() for c in ln.strip("|").split("|")] for ln in lines]
    return [dict(zip(cells[0], row, strict=True)) for row in cells[2:]]


CELL = re.compile(r"^(?:(\*\*)?(-?\d+\.\d+)\**|–)(?: ± (\d+\.\d+))?(?: \[([-\d.e]+)\])?$")


def parse_cell(cell: str) -> tuple[float | None, bool, float | None]:
    """(value, bold, paper) of a Markdown cell."""
    m = CELL.match(cell)
    assert m, f"unparsable cell {cell!r}"
    return (float(m[2]) if m[2] else None), bool(m[1]), (float(m[4]) if m[4] else None)


# ------------------------------------------------------------------------------------------ end to end


@pytest.mark.slow
def test_tiny_leaderboard_writes_tables_equal_to_each_runs_metrics(full):
    plan, records, out, seconds = full
    for name in ("leaderboard.md", "runs.json", "findings.json", "registry.toml"):
        assert (out / name).is_file(), name
    assert (out / "plots" / "encoder_ablation.png").stat().st_size > 1000
    schedule = RunConfig.from_dict(plan.runs[0].config).schedule_summary()
    assert "- budget: `tiny` with " in (text := (out / "leaderboard.md").read_text())
    assert f"({schedule})" in text and schedule.startswith("1 + 0 epochs"), schedule
    assert [r.name for r in records] == [
        "suc-pgp-seed0",
        "gat2-pgp-seed0",
        "gat2-lv_only-seed0",
        "gat2-broken-seed0",
        "gat2-nosuch-seed0",
    ], "each distinct combination once: gat2+pgp is in both tables"
    expected = {
        "encoder_ablation": [("E_suc", "suc-pgp"), ("+ GAT x 2", "gat2-pgp")],
        "decoder_ablation": [
            ("LV only", "gat2-lv_only"),
            ("Traversals + LV", "gat2-pgp"),
            ("Broken MTP", None),
            ("Unknown decoder", None),
        ],
    }
    paper = {t.name: {r.label: r.paper for r in t.rows} for t in plan.tables}
    for table in plan.tables:
        rows = list(csv.DictReader((out / "tables" / f"{table.name}.csv").open()))
        md = md_rows(out / "tables" / f"{table.name}.md")
        assert [r["label"] for r in rows] == [label for label, _ in expected[table.name]]
        assert list(md[0]) == ["Model", "Encoder", "Decoder", *table.metrics, "Seeds"]
        assert [r["Model"] for r in md] == [label for label, _ in expected[table.name]]
        for (label, name), row, mrow in zip(expected[table.name], rows, md, strict=True):
            if name is None:
                assert row["status"] == "failed" and row["error"]
                assert all(parse_cell(mrow[m])[0] is None for m in table.metrics)
                continue
            metrics = run_metrics(out, name)
            assert row["status"] == "done" and row["seeds_done"] == "1"
            for m in table.metrics:
                assert float(row[m]) == metrics[m], (table.name, label, m)
                value, _, paper_value = parse_cell(mrow[m])
                assert value == pytest.approx(metrics[m], abs=5e-4), (table.name, label, m)
                assert paper_value == paper[table.name][label].get(m)
                assert (row[f"{m}_paper"] != "") == (m in paper[table.name][label])
    # bold marks the best of each column (lowest; highest for the diversity columns)
    md = md_rows(out / "tables" / "decoder_ablation.md")
    for m in ("minADE_10", "lanes_10"):
        values = {r["Model"]: parse_cell(r[m]) for r in md if parse_cell(r[m])[0] is not None}
        best = (max if m in DIVERSITY_METRICS else min)(v for v, _, _ in values.values())
        assert all(bold == (v == best) for v, bold, _ in values.values()), m
    # each row against the full model (gat2 + pgp); one seed a row: shown, never decided
    comps = json.loads((out / "comparisons.json").read_text())["tables"]
    (suc,) = comps["encoder_ablation"]
    cell = suc["metrics"]["minADE_10"]
    suc_m, full_m = run_metrics(out, "suc-pgp"), run_metrics(out, "gat2-pgp")
    assert cell["estimate"] == pytest.approx(suc_m["minADE_10"] - full_m["minADE_10"], abs=1e-5)
    # the fixture's test split is one scene: its targets say nothing about another scene, so no interval
    assert cell["scenes"] == 1 and cell["low"] is None and cell["high"] is None and cell["seeds"] == [1, 1]
    # the paper's 1.03 vs 1.02 is within its printed rounding: no claim, not judged, not in the family
    assert cell["targets"] > 0 and cell["verdict"] is None and cell["claim"] is False
    assert cell["paper"] == pytest.approx(0.01) and "adjusted_low" not in cell
    claimed = suc["metrics"]["minADE_5"]
    assert claimed["verdict"] == INCONCLUSIVE and claimed["claim"]  # paper: 1.35 vs 1.31, but one seed
    # one seed a row: outside the Holm family (nothing to decide), its interval left unadjusted
    assert claimed["family"] == 0 and claimed["adjusted_level"] == pytest.approx(0.95)
    assert claimed["p_adjusted"] is None
    assert "Difference from the full model (gat2 + pgp)" in (out / "leaderboard.md").read_text()
    print(f"tiny leaderboard: {seconds:.1f} s")


@pytest.mark.slow
def test_the_report_shows_convergence_curves_wall_time_and_the_command(full, tmp_path):
    """Per model the selected epochs and the last-fifth gain (from each run's log), a figure of
    every run's validation curve, one run per decoder in full, the sweep's wall time and its command."""
    plan, records, _, _ = full
    out = tmp_path / "again"
    command = "predzoo leaderboard --budget tiny --out again"
    machine = describe()
    written = write_report(plan, records, out, commands=[command], machines=[machine])
    text = (out / "leaderboard.md").read_text()
    assert f"- command: `{command}`" in text and f"- machine: {machine}\n" in text
    stored = json.loads((out / "runs.json").read_text())
    assert stored["commands"] == [command] and stored["machines"] == [machine]
    assert re.search(r"^- wall time: \d+:\d\d with at least one run training", text, re.M)
    # a second sitting's command is listed after the first's; a repeated one once
    text = (
        write_report(
            plan, records, out, commands=[command, "predzoo leaderboard --more"], machines=["a bigger one"]
        )["leaderboard.md"]
    ).read_text()
    assert f"- commands:\n  - `{command}`\n  - `predzoo leaderboard --more`\n" in text
    assert f"- machines:\n  - {machine}\n  - a bigger one\n" in text
    section = text.split("## Training: did every run converge?")[1].split("\n## ")[0]
    rows = {r["Model"]: r for r in md_rows_of(section)}
    assert set(rows) == {"suc + pgp", "gat2 + pgp", "gat2 + lv_only"}  # the finished combinations
    for name in ("suc-pgp", "gat2-pgp", "gat2-lv_only"):
        (run_dir,) = (full[2] / "runs").glob(f"{name}-*")
        log = [json.loads(line) for line in (run_dir / "log.jsonl").read_text().splitlines()]
        curve = [h["val_minADE_10"] for h in log]
        row = rows[name.replace("-", " + ", 1)]
        assert row["selected epoch"] == f"{curve.index(min(curve)) + 1}/{len(curve)}"
        assert float(row["best validation minADE_10 (mean)"]) == pytest.approx(min(curve), abs=5e-4)
        assert row["spread between seeds"] == "–"  # one seed a combination here
        status = json.loads((run_dir / "status.json").read_text())
        (span,) = status["spans"]  # the worker keeps every attempt's span
        assert span[0] == status["started"] and span[1] >= status["finished"] - 1
    assert written["learning-curves.png"].stat().st_size > 1000
    assert (out / "plots" / "curves" / "gat2-pgp-seed0.png").is_file()
    assert (out / "plots" / "curves" / "gat2-lv_only-seed0.png").is_file()
    assert "## What SUMO-town can and cannot show" not in text  # the fixture dataroot is not SUMO-town


def test_the_machines_of_a_sweep_are_where_its_runs_trained(tmp_path):
    """This machine for a sitting, the cluster for Ray, the shards' machines (not the merger) for --merge."""
    import argparse

    from predzoo.commands.leaderboard import _machines

    here = describe()
    assert re.fullmatch(r".+, \d+ CPUs( \(.+\))?, \d+\.\d GiB memory, .+", here)
    args = argparse.Namespace(merge=None, executor="process", ray_address=None)
    assert _machines(args) == [here]
    args.executor, args.ray_address = "ray", "10.0.0.1:6379"
    assert _machines(args) == [f"the Ray cluster at 10.0.0.1:6379; driver: {here}"]
    shard = tmp_path / "shard"
    shard.mkdir()
    (shard / "runs.json").write_text(json.dumps({"machines": ["node 7"], "commands": []}))
    assert _machines(argparse.Namespace(merge=[shard, tmp_path / "missing"], executor="process")) == [
        "node 7"
    ]


@pytest.mark.slow
def test_the_forkserver_preloads_every_predzoo_module_a_run_imports(full, tmp_path):
    """A run forked by the forkserver must import no predzoo module from disk: one that did would mix the
    code the sweep started with (preloaded) and whatever the checkout holds now (a sweep broke that way
    when the checkout was edited mid-sweep: ``ImportError: cannot import name ...``)."""
    _, _, out, _ = full
    (run_dir,) = (out / "runs").glob("gat2-pgp-*")
    spec = json.loads((run_dir / "spec.json").read_text())
    script = f"""
import importlib, json, sys
from pathlib import Path
from predzoo.leaderboard.worker import PRELOAD, work
for name in PRELOAD:
    importlib.import_module(name)
before = {{m for m in sys.modules if m.startswith("predzoo")}}
work(json.loads({json.dumps(json.dumps(spec))}), Path({str(tmp_path)!r}))
print(json.dumps(sorted(m for m in sys.modules if m.startswith("predzoo") and m not in before)))
"""
    env = {**os.environ, "OMP_NUM_THREADS": "1"}
    done = subprocess.run([sys.executable, "-c", script], capture_output=True, text=True, env=env, check=True)
    assert json.loads(done.stdout.strip().splitlines()[-1]) == []


def test_a_failing_combination_is_reported_with_its_error_and_the_others_finish(full):
    _, records, out, _ = full
    by_name = {r.name: r for r in records}
    assert {n for n, r in by_name.items() if r.state == "done"} == {
        "suc-pgp-seed0",
        "gat2-pgp-seed0",
        "gat2-lv_only-seed0",
    }
    broken, unknown = by_name["gat2-broken-seed0"], by_name["gat2-nosuch-seed0"]
    assert broken.state == "failed" and "must match the size" in broken.error  # crashed inside its worker
    assert unknown.state == "failed" and "unknown decoder 'nosuch'" in unknown.error  # never started
    stored = {r["folder"]: r for r in json.loads((out / "runs.json").read_text())["runs"]}
    assert stored[broken.folder]["state"] == "failed" and stored[broken.folder]["error"] == broken.error
    status = json.loads((out / "runs" / broken.folder / "status.json").read_text())
    assert status["state"] == "failed" and status["error"] == broken.error
    assert "Traceback" in (out / "runs" / broken.folder / "worker.log").read_text()
    report = (out / "leaderboard.md").read_text()
    failed = report.split("## Failed runs")[1].split("##")[0]
    assert f"`gat2-broken-seed0`: {broken.error}" in failed and "`gat2-nosuch-seed0`" in failed
    runs_table = report.split("## Runs")[1]
    assert f"| `runs/{broken.folder}` |" in runs_table, "folders relative to the report, so a copy reads"
    assert str(out) not in runs_table
    for rec in records:
        if rec.state == "done":
            assert rec.digest and rec.wall_s and rec.wall_s > 0 and rec.metrics and rec.attempts == 1


def expected_findings(out: Path) -> dict[str, str]:
    """What the findings must say: one seed per row, so no comparison may decide (training noise unmeasured)."""
    return {
        # traversal-conditioned: pgp; others measured: lv_only (the broken MTP failed)
        "offroad": INCONCLUSIVE,
        "lanes": INCONCLUSIVE,
        "speed": NOT_MEASURED,  # no traversal_only row
        "encoder": NOT_MEASURED,  # no suc_prox, suc_prox_attn rows
    }


def test_findings_say_what_the_numbers_say(full):
    _, _, out, _ = full
    found = {f["id"]: f for f in json.loads((out / "findings.json").read_text())["findings"]}
    assert {k: f["status"] for k, f in found.items()} == expected_findings(out)
    section = (out / "leaderboard.md").read_text().split("## The paper's findings on this data")[1]
    for f in found.values():
        assert f"**{f['status']}** — {f['claim']}" in section


def test_findings_holds_contradicted_inconclusive_and_not_measured():
    rng = np.random.default_rng(0)
    tokens = np.array([f"t{i}" for i in range(400)])
    spread = rng.normal(0, 1, 400)  # per-target difficulty, shared by every model (cancels when paired)

    def res(seeds=3, noise=0.01, **means):
        """Seeds of one combination: per-target values = mean + difficulty + small seed noise."""
        out, per = [], []
        for _ in range(seeds):
            vals = {k: v + spread + rng.normal(0, noise, 400) for k, v in means.items()}
            out.append({k: float(x.mean()) for k, x in vals.items()})
            per.append(PerTargetValues(tokens, vals))
        return out, per

    def judge(spec, plugins=None):
        made = {c: res(**kw) for c, kw in spec.items()}
        results = {c: m for c, (m, _) in made.items()}
        targets = {c: p for c, (_, p) in made.items()}
        return {f.id: f for f in findings(results, plugins, targets)}

    good = {
        ("gat2", "pgp"): dict(OffRoadRate=0.03, lanes_10=1.4, var_speed_10=4.0),
        ("gat2", "traversal_only"): dict(OffRoadRate=0.04, var_speed_10=2.3),
        ("gat2", "lv_only"): dict(OffRoadRate=0.05, lanes_10=1.2),
        ("gat2", "mtp"): dict(OffRoadRate=0.08),
        ("suc", "pgp"): dict(minADE_10=1.03),
        ("suc_prox", "pgp"): dict(minADE_10=1.01),
        ("suc_prox_attn", "pgp"): dict(minADE_10=1.00),
    }
    found = judge(good)
    assert {k: f.status for k, f in found.items()} == dict.fromkeys(
        ("offroad", "lanes", "speed", "encoder"), HOLDS
    )
    est, lo, hi = found["lanes"].intervals["gat2+pgp − gat2+lv_only"]
    assert lo < 0.2 < hi and est == pytest.approx(0.2, abs=0.01)
    assert "400 paired targets" in found["lanes"].detail
    bad = {
        **good,
        ("gat2", "traversal_only"): dict(OffRoadRate=0.06, var_speed_10=5.0),  # above lv_only's 0.05
        ("gat2", "lv_only"): dict(OffRoadRate=0.05, lanes_10=1.6),
        ("suc_prox_attn", "pgp"): dict(minADE_10=1.02),  # attention makes it worse
    }
    assert {k: f.status for k, f in judge(bad).items()} == dict.fromkeys(
        ("offroad", "lanes", "speed", "encoder"), CONTRADICTED
    )
    tie = {**good, ("gat2", "lv_only"): dict(OffRoadRate=0.05, lanes_10=1.4)}
    assert judge(tie)["lanes"].status == INCONCLUSIVE
    assert all(f.status == NOT_MEASURED for f in findings({}))
    # one seed a row: the interval covers the targets only; nothing is decided however far apart
    one = {c: res(seeds=1, **kw) for c, kw in good.items()}
    found = findings({c: m for c, (m, _) in one.items()}, None, {c: p for c, (_, p) in one.items()})
    assert {f.status for f in found} == {INCONCLUSIVE}
    # the Holm family is what can decide: with mtp at one seed, offroad's m is 2 of its 4 comparisons
    part = judge({**good, ("gat2", "mtp"): dict(seeds=1, OffRoadRate=0.08)})["offroad"]
    assert "Holm interval of 2)" in part.detail and "of 4" not in part.detail

    # decoders are recognised by plugin: a preset "trav" of traversal_only counts as traversal-conditioned
    renamed = {("gat2", "trav"): dict(OffRoadRate=0.01), ("gat2", "mtp"): dict(OffRoadRate=0.02)}
    offroad = judge(renamed, {"trav": "traversal_only"})["offroad"]
    assert offroad.status == HOLDS and "gat2+trav" in offroad.detail
    assert offroad.detail.endswith("judged without pgp, lv_only, goals_lv (not measured)")


def test_a_report_on_few_test_scenes_says_its_intervals_claim_too_much():
    from predzoo.leaderboard.report import intervals_section

    assert any(
        line.startswith("**Few scenes.** These comparisons cluster 12") for line in intervals_section([], 12)
    )
    for scenes in (0, 120):  # unknown, or enough
        assert not any("Few scenes" in line for line in intervals_section([], scenes))


def test_a_choose_row_shows_the_candidate_with_the_best_validation_metric(full, data, registry, tmp_path):
    """A row with ``choose`` trains every candidate and shows the one with the lowest best validation
    minADE_10 (the model-selection split's, from log.jsonl), never looking at the test split."""
    _, records, out, _ = full
    text = registry.read_text() + (
        '\n[leaderboard.chosen]\ncaption = "Chosen"\nmetrics = ["minADE_10"]\n'
        'rows = [{ encoder = "gat2", decoder = "pgp", label = "best of two", choose = ["lv_only", "pgp"] }]\n'
    )
    (tmp_path / "registry.toml").write_text(text)
    plan = build_plan(
        data, tables=["chosen"], budget="tiny", overrides=TINY, registry=tmp_path / "registry.toml"
    )
    assert {r.combo for r in plan.runs} == {("gat2", "lv_only"), ("gat2", "pgp")}
    best = {}
    for name in ("gat2-lv_only-seed0", "gat2-pgp-seed0"):
        log = (out / "runs" / next(r for r in records if r.name == name).folder / "log.jsonl").read_text()
        best[name.split("-")[1]] = min(json.loads(line)["val_minADE_10"] for line in log.splitlines())
    chosen = min(best, key=best.__getitem__)
    write_report(plan, records, tmp_path / "lb", plots=False)
    (row,) = md_rows(tmp_path / "lb" / "tables" / "chosen.md")
    assert row["Decoder"] == chosen
    assert (
        f"best of two: `{chosen}`, the lowest mean best validation minADE_10"
        in (tmp_path / "lb" / "leaderboard.md").read_text()
    )
    bad = text.replace('choose = ["lv_only", "pgp"]', 'choose = ["lv_only"]')
    (tmp_path / "registry.toml").write_text(bad)
    with pytest.raises(PredzooError, match="must include the row's decoder 'pgp'"):
        build_plan(data, tables=["chosen"], budget="tiny", registry=tmp_path / "registry.toml")


def test_rescore_scores_the_kept_checkpoints_to_the_same_metrics(full, tmp_path, capsys):
    """--rescore trains nothing: it scores each finished run's best.pt again, and this predzoo on the
    same data gives back the metrics the sweep wrote, to 1e-6; a run without best.pt is kept as it was."""
    _, records, out, _ = full
    copy = tmp_path / "lb"
    shutil.copytree(out, copy)
    before = {r.name: dict(r.metrics) for r in records if r.state == DONE}
    (copy / "runs" / next(r for r in records if r.name == "gat2-lv_only-seed0").folder / "best.pt").unlink()
    for rec in records:
        if rec.state == DONE:
            (copy / "runs" / rec.folder / "metrics.json").write_text("{}")  # a re-score must rewrite it
    assert main(["leaderboard", "--rescore", "--out", str(copy)]) == 1  # the broken run still failed
    text = capsys.readouterr().out
    assert "re-scored 2 run(s)" in text and "gat2-lv_only-seed0: no best.pt" in text
    runs = {
        (r := RunRecord.from_json(d)).name: r for d in json.loads((copy / "runs.json").read_text())["runs"]
    }
    for name in ("suc-pgp-seed0", "gat2-pgp-seed0"):
        assert runs[name].metrics.keys() == before[name].keys()
        for m, v in before[name].items():
            assert runs[name].metrics[m] == pytest.approx(v, abs=1e-6, nan_ok=True), (name, m)
    assert (copy / "tables" / "encoder_ablation.md").read_text() == (
        out / "tables" / "encoder_ablation.md"
    ).read_text()
    assert main(["leaderboard", "--rescore", "--merge", str(copy), "--out", str(tmp_path / "m")]) == 1
    assert "re-score each shard, then --merge" in capsys.readouterr().err
    # a damaged checkpoint fails its own re-score, in one line; the others are re-scored and reported
    (copy / "runs" / next(r for r in records if r.name == "gat2-pgp-seed0").folder / "best.pt").write_bytes(
        b"x"
    )
    assert main(["leaderboard", "--rescore", "--out", str(copy)]) == 1
    text = capsys.readouterr().out
    assert "re-scoring failed gat2-pgp-seed0: CheckpointError" in text and "re-scored 1 run(s)" in text


@pytest.mark.slow
def test_ship_writes_one_model_per_finished_row_that_loads_by_name_with_its_figures(
    full, fixture_root, caches, tmp_path
):
    from predzoo.leaderboard.ship import ship
    from predzoo.leaderboard.zoo_check import CheckSplit, check_metrics, split_facts
    from predzoo.pipeline import DataSource
    from predzoo.zoo import INDEX as INDEX_NAME
    from predzoo.zoo import load_shipped

    _, _, out, _ = full
    check = CheckSplit(
        DataSource(fixture_root, VERSION, *SPLITS), caches["test"], split_facts(caches["test"])
    )
    zoo = tmp_path / "zoo"
    models, left = ship(out, zoo, check)
    assert [m.name for m in models] == ["suc-pgp", "gat2-pgp", "gat2-lv_only"]  # in the tables' order
    assert [line.split(" (")[0] for line in left] == ["gat2-broken", "gat2-nosuch"]
    gat2 = models[1]
    assert gat2.rows == ("Encoder ablations: + GAT x 2", "Decoder ablations: Traversals + LV")
    for m in models:
        run = json.loads((out / "runs" / m.facts["from_run"] / "metrics.json").read_text())
        assert m.metrics == run["metrics"] and m.seed == run["run"]["seed"] == 0
        model, ckpt = load_shipped(m.name, zoo)
        assert "optimizer" not in ckpt
        assert check_metrics(model, m.seed, check) == m.check_metrics
        assert f"`{m.name}`" in m.card_text() or m.name in m.card_text()
    again, _ = ship(out, zoo, check)  # shipping again replaces the zoo's own files
    assert [m.sha256 for m in again] == [m.sha256 for m in models]

    (zoo / "weights" / "mine.pt").write_bytes(b"a user's file")  # a file the index does not list
    with pytest.raises(PredzooError, match=r"holds files that are not its zoo's \(weights/mine.pt"):
        ship(out, zoo, check)
    assert (zoo / "weights" / "mine.pt").read_bytes() == b"a user's file"
    for name, content in (("notes.txt", "mine"), (INDEX_NAME, '{"mine": true}')):
        mine = tmp_path / name
        mine.mkdir()
        (mine / name).write_text(content)
        with pytest.raises(PredzooError, match="pick a new folder"):
            ship(out, mine, check)
        assert [p.name for p in mine.iterdir()] == [name] and (mine / name).read_text() == content


def test_ship_leaves_the_zoo_as_it_was_when_a_row_fails_or_nothing_finished(
    full, fixture_root, caches, tmp_path, monkeypatch
):
    from predzoo.leaderboard import ship as shipping
    from predzoo.leaderboard import zoo_check
    from predzoo.pipeline import DataSource

    _, _, out, _ = full
    check = zoo_check.CheckSplit(DataSource(fixture_root, VERSION, *SPLITS), caches["test"], {})
    zoo = tmp_path / "zoo"
    shipping.ship(out, zoo, check)
    before = {p.relative_to(zoo): p.read_bytes() for p in zoo.rglob("*") if p.is_file()}

    def fails(model, seed, split):
        raise PredzooError("scoring failed")

    monkeypatch.setattr(shipping, "check_metrics", fails)
    with pytest.raises(PredzooError, match="scoring failed"):
        shipping.ship(out, zoo, check)
    assert {p.relative_to(zoo): p.read_bytes() for p in zoo.rglob("*") if p.is_file()} == before
    monkeypatch.undo()

    empty = tmp_path / "lb"
    empty.mkdir()
    data = json.loads((out / "runs.json").read_text())
    data["runs"] = [{**r, "state": "queued", "metrics": None} for r in data["runs"]]
    (empty / "runs.json").write_text(json.dumps(data))
    with pytest.raises(PredzooError, match="nothing to ship"):
        shipping.ship(empty, zoo, check)
    assert {p.relative_to(zoo): p.read_bytes() for p in zoo.rglob("*") if p.is_file()} == before


def test_ship_refuses_a_user_s_staging_folder_finishes_a_cut_short_move_and_skips_a_bad_name(
    full, fixture_root, caches, tmp_path, monkeypatch
):
    from predzoo.leaderboard import ship as shipping
    from predzoo.leaderboard import zoo_check
    from predzoo.pipeline import DataSource
    from predzoo.zoo import load_shipped

    _, _, out, _ = full
    check = zoo_check.CheckSplit(DataSource(fixture_root, VERSION, *SPLITS), caches["test"], {})
    zoo = tmp_path / "zoo"
    (zoo / ".ship").mkdir(parents=True)
    (zoo / ".ship" / "mine.txt").write_text("mine")

    def never() -> zoo_check.CheckSplit:
        raise AssertionError("the check split is made only after --from and --out passed their checks")

    with pytest.raises(PredzooError, match=r"holds a \.ship that predzoo did not write"):
        shipping.ship(out, zoo, never)
    assert [p.name for p in zoo.rglob("*")] == [".ship", "mine.txt"]
    shutil.rmtree(zoo)
    with monkeypatch.context() as m, pytest.raises(PredzooError, match="nothing to ship"):
        m.setattr(shipping, "median_seed", lambda values: None)  # every row left out
        shipping.ship(out, zoo, lambda: check)
    assert not zoo.exists()  # a failed first ship leaves no folder behind

    def killed_after_one_file(staging, out_, entries, old):  # a kill mid-move: no cleanup runs either
        os.replace(staging / entries[0]["weights"], out_ / entries[0]["weights"])
        raise RuntimeError("killed")

    with monkeypatch.context() as m:
        m.setattr(shipping, "_move_into_place", killed_after_one_file)
        m.setattr(shipping.shutil, "rmtree", lambda *a, **k: None)
        (zoo / "weights").mkdir(parents=True)
        with pytest.raises(RuntimeError, match="killed"):
            shipping.ship(out, zoo, check)
    assert [p.name for p in (zoo / "weights").iterdir()] == ["suc-pgp.pt"] and not (
        zoo / "models.json"
    ).exists()
    models, _ = shipping.ship(out, zoo, check)  # the staged file is the zoo's own: shipping again finishes
    assert [m.name for m in models] == ["suc-pgp", "gat2-pgp", "gat2-lv_only"] and not (
        zoo / ".ship"
    ).exists()
    assert load_shipped("suc-pgp", zoo)[0] is not None

    real_rows = shipping.finished_rows

    def hostile(plan, records):  # a combination named so that its files would land outside the zoo
        done, left = real_rows(plan, records)
        first = next(iter(done))
        return {("../../evil", "pgp") if k == first else k: v for k, v in done.items()}, left

    monkeypatch.setattr(shipping, "finished_rows", hostile)
    models, left = shipping.ship(out, tmp_path / "zoo2", check)
    assert [m.name for m in models] == ["gat2-pgp", "gat2-lv_only"]
    assert any(line.startswith("'../../evil-pgp': not a model name") for line in left)
    assert not list(tmp_path.parent.rglob("evil*"))


def test_the_shipped_seed_is_the_one_nearest_the_median():
    from predzoo.leaderboard.ship import median_seed

    assert median_seed({0: 1.3, 1: 1.1, 2: 1.2}) == 2
    assert median_seed({0: 1.0, 1: 2.0}) == 0  # a tie: the lower seed
    assert median_seed({0: float("nan"), 1: 1.5, 2: 1.4, 3: 1.6}) == 1  # the median of the finite: 1.5
    assert median_seed({0: 1.0, 1: 4.0, 2: 3.0, 3: 2.0}) == 2  # an even count: 2.5, as near 2 as 3
    assert median_seed({4: 1.0}) == 4
    assert median_seed({0: float("nan"), 1: float("nan")}) is None  # nothing finite: nothing ships


def test_shards_merge_to_the_unsharded_tables(full, tmp_path, data, registry, caches):
    plan, _, out, _ = full
    parts = [tmp_path / "shard-1", tmp_path / "shard-2"]
    seen = []
    for i, part in enumerate(parts, start=1):
        shard_plan = tiny_plan(data, registry)
        assert shard_plan.identity() == plan.identity()
        # the second shard starts each worker as `python -m predzoo.leaderboard.worker`: same numbers
        launcher = "forkserver" if i == 1 else "subprocess"
        records = run_leaderboard(
            shard_plan, part, shard=(i, 2), caches=caches, console=quiet(), live=False, launcher=launcher
        )
        write_report(shard_plan, records, part, [f"{i}/2"])
        seen.append({r.key for r in records if r.state != "other shard"})
    assert not seen[0] & seen[1] and seen[0] | seen[1] == {r.key for r in plan.runs}
    assert (
        main(["leaderboard", "--merge", *map(str, parts), "--out", str(tmp_path / "merged")]) == 1
    )  # 2 failed
    for name in sorted(p.name for p in (out / "tables").iterdir()):
        assert (tmp_path / "merged" / "tables" / name).read_text() == (out / "tables" / name).read_text(), (
            name
        )
    merged = json.loads((tmp_path / "merged" / "runs.json").read_text())
    assert merged["shards"] == ["1/2", "2/2"]
    other = tiny_plan(data, registry, seeds=2)
    write_report(other, [RunRecord.of(r, None) for r in other.runs], tmp_path / "other")
    with pytest.raises(PredzooError, match="another leaderboard"):
        merge([parts[0], tmp_path / "other"])


def test_a_merge_takes_worker_time_from_each_run_s_status(full, tmp_path):
    """A run folder's ``status.json`` is the run's own account (a repaired or resumed attempt rewrites
    it); the merged records and the report's worker time follow it, not a stale ``runs.json``."""
    import shutil

    _, records, out, _ = full
    copy = tmp_path / "copy"
    shutil.copytree(out, copy)
    done = next(r for r in records if r.state == "done")
    status_path = copy / "runs" / done.folder / "status.json"
    status = json.loads(status_path.read_text())
    status.update(wall_s=1234.5, attempts=3)
    status_path.write_text(json.dumps(status))
    _, merged, _ = merge([copy])
    mine = next(r for r in merged if r.key == done.key)
    assert (mine.wall_s, mine.attempts) == (1234.5, 3)
    others = {r.key: r.wall_s for r in merged if r.key != done.key}
    assert others == {r.key: r.wall_s for r in records if r.key != done.key}


@pytest.mark.slow
def test_a_killed_leaderboard_resumes_and_trains_only_what_had_not_finished(
    env, caches, fixture_root, registry, tmp_path
):
    out = tmp_path / "killed"
    args = ["leaderboard", "--registry", str(registry), "--tables", "encoder", "--budget", "tiny"]
    args += [
        "--dataroot",
        str(fixture_root),
        "--version",
        VERSION,
        "--splits",
        ",".join(SPLITS),
        "--out",
        str(out),
    ]
    # three fine-tuning epochs: the kill lands after the second run's first epoch, and three more epochs
    # and its scoring leave a margin of seconds before it could finish, even on a loaded machine
    args += ["--pretrain-epochs", "1", "--finetune-epochs", "3", "--num-samples", "40"]
    args += ["--train-limit", "48", "--val-limit", "32", "--batch-size", "16", "--jobs", "1"]
    proc = subprocess.Popen(
        [sys.executable, "-m", "predzoo", *args],
        start_new_session=True,  # its own process group: the kill takes the workers too, not pytest
        stdout=subprocess.DEVNULL,
        stderr=subprocess.DEVNULL,
        env={**os.environ},
    )
    try:
        deadline = time.monotonic() + 150
        while time.monotonic() < deadline and proc.poll() is None:
            first = list(out.glob("runs/suc-pgp-seed0-*/metrics.json"))
            second = list(out.glob("runs/gat2-pgp-seed0-*/log.jsonl"))  # written after its last.pt
            if first and second and second[0].stat().st_size:
                break
            time.sleep(0.02)
        os.killpg(proc.pid, signal.SIGKILL)  # the leaderboard and its workers, mid-run, no cleanup
    finally:
        proc.wait(timeout=30)
    (first_dir,) = out.glob("runs/suc-pgp-seed0-*")
    (second_dir,) = out.glob("runs/gat2-pgp-seed0-*")
    assert (first_dir / "metrics.json").is_file() and not (second_dir / "metrics.json").exists()
    first_metrics = (first_dir / "metrics.json").stat().st_mtime_ns
    second_log = (second_dir / "log.jsonl").read_text()
    assert second_log, "the second run had finished an epoch when it was killed"

    assert main(args) == 0
    assert (first_dir / "metrics.json").stat().st_mtime_ns == first_metrics, (
        "a finished run is never retrained"
    )
    assert json.loads((first_dir / "status.json").read_text())["attempts"] == 1
    status = json.loads((second_dir / "status.json").read_text())
    assert status["state"] == "done" and status["attempts"] == 2
    log = (second_dir / "log.jsonl").read_text()
    assert log.startswith(second_log), "the killed run continued from its last.pt, not from scratch"
    epochs = [json.loads(line)["epoch"] for line in log.splitlines()]
    assert epochs[0] == 0 and epochs[-1] == 3 and epochs == sorted(epochs), epochs
    history = torch.load(second_dir / "last.pt", weights_only=False)["history"]
    assert [h["epoch"] for h in history] == [0, 1, 2, 3]
    stored = {r["folder"]: r for r in json.loads((out / "runs.json").read_text())["runs"]}
    assert stored[first_dir.name]["reused"] and not stored[second_dir.name]["reused"]


# ------------------------------------------------------------------------------------------ plan, CLI, view


def test_the_real_registry_plans_every_table_with_accumulator_metric_keys(env, data):
    plan = build_plan(data, budget="tiny", registry=ROOT / "registry.toml", extra_rows=[])
    names = [t.name for t in plan.tables]
    assert names[:4] == [
        "encoder_ablation",
        "decoder_ablation",
        "lateral_diversity",
        "longitudinal_diversity",
    ]
    for table in plan.tables:
        assert set(table.metrics) <= set(METRIC_ORDER), (table.name, table.metrics)
        for row in table.rows:
            assert set(row.paper) <= set(table.metrics) | set(DIVERSITY_METRICS), (table.name, row.label)
    by_name = {t.name: t for t in plan.tables}
    assert by_name["decoder_ablation"].metrics == MAIN_METRICS
    assert by_name["lateral_diversity"].metrics == ("lanes_10", "var_yaw_10")
    comparison = by_name[COMPARISON_TABLE]
    assert {r.decoder for r in comparison.rows} == set(load_presets(ROOT / "registry.toml").decoders)
    assert {r.encoder for r in comparison.rows} == {"gat2"}
    assert next(r for r in comparison.rows if r.decoder == "pgp").label == "Traversals + LV"
    combos = [r.combo for r in plan.runs]
    # 7 encoders × pgp + 4 other decoders of the paper + MultiPath, CoverNet at three ε, MTR with gat2
    assert len(combos) == len(set(combos)) == 16
    assert all(r.error is None for r in plan.runs)
    heads = by_name["heads"]
    assert heads.caption == "Prediction heads on the gat2 encoder"
    assert [r.decoder for r in heads.rows] == ["mtp", "multipath", "covernet", "mtr", "pgp"]
    covernet = next(r for r in heads.rows if r.decoder == "covernet")
    assert covernet.choose == ("covernet_eps2", "covernet", "covernet_eps8")
    assert {("gat2", d) for d in covernet.choose} <= set(combos)  # every candidate is trained
    assert next(r for r in heads.rows if r.decoder == "covernet").paper == {
        "minADE_5": 1.96,
        "minADE_10": 1.48,
        "MissRate_2_5": 0.67,
    }
    assert {"lanes_10", "var_speed_10"} <= set(heads.metrics)
    shards = [plan.shard(i, 3) for i in (1, 2, 3)]
    assert sorted(r.key for s in shards for r in s) == sorted(r.key for r in plan.runs)
    assert [
        t.name
        for t in build_plan(data, tables=["diversity"], registry=ROOT / "registry.toml", extra_rows=[]).tables
    ] == [
        "lateral_diversity",
        "longitudinal_diversity",
    ]
    assert (
        build_plan(data, budget="paper", registry=ROOT / "registry.toml", extra_rows=[])
        .runs[0]
        .config["pretrain_epochs"]
        == 100
    )


def test_a_plugin_decoder_without_a_preset_gets_one_with_its_defaults(tmp_path):
    text = with_plugin_decoders(REGISTRY, ["constvel"])
    (tmp_path / "registry.toml").write_text(text)
    presets = load_presets(tmp_path / "registry.toml", check_plugins=False)
    assert presets.decoders["constvel"].plugin == "constvel" and presets.decoders["constvel"].options == {}
    assert with_plugin_decoders(REGISTRY, []) == REGISTRY


def test_cli_errors_and_dry_run(env, fixture_root, registry, tmp_path, capsys):
    base = ["leaderboard", "--registry", str(registry), "--dataroot", str(fixture_root), "--version", VERSION]
    base += ["--splits", ",".join(SPLITS), "--out", str(tmp_path / "lb")]
    assert main([*base, "--tables", "encodr"]) == 1
    assert "unknown table 'encodr'" in capsys.readouterr().err
    assert main([*base, "--shard", "3/2"]) == 1
    assert "--shard 3/2" in capsys.readouterr().err
    assert main([*base, "--tables", "decoder", "--dry-run", "--shard", "1/2"]) == 0
    lines = capsys.readouterr().out.split("\n")
    listed = [ln.split()[0] for ln in lines if "seed0" in ln]
    assert listed == ["gat2-lv_only-seed0", "gat2-pgp-seed0", "gat2-broken-seed0"]
    assert sum("other shard" in ln for ln in lines) == 1
    assert main(["leaderboard", "--merge", str(tmp_path / "nowhere")]) == 1
    assert "not a predzoo leaderboard output" in capsys.readouterr().err
    with pytest.raises(SystemExit):
        main(["leaderboard", "--help"])
    helped = capsys.readouterr().out
    assert "--budget paper" in helped and "``" not in helped  # the docstring as plain text


def test_cli_rejects_a_bad_executor_address_shard_or_seed_count_before_any_work(
    env, fixture_root, registry, tmp_path, capsys, monkeypatch
):
    out = tmp_path / "never"
    base = ["leaderboard", "--registry", str(registry), "--dataroot", str(fixture_root), "--version", VERSION]
    base += ["--splits", ",".join(SPLITS), "--out", str(out)]
    for k in ("SLURM_ARRAY_TASK_ID", "SLURM_ARRAY_TASK_COUNT"):
        monkeypatch.delenv(k, raising=False)
    with socket.socket() as s:  # a port nobody listens on
        s.bind(("127.0.0.1", 0))
        port = s.getsockname()[1]
    cases = {
        ("--executor", "raay"): "unknown executor 'raay' (known: process, ray); did you mean 'ray'?",
        ("--shard", "auto"): "--shard auto: not a SLURM array task",
        ("--seeds", "0"): "--seeds must be at least 1, got 0",
        ("--cpus-per-run", "0"): "--cpus-per-run must be at least 1, got 0",
        ("--ray-address", "127.0.0.1:1"): "--ray-address needs --executor ray",
    }
    if importlib.util.find_spec("ray") is not None:
        cases[("--executor", "ray", "--ray-address", f"127.0.0.1:{port}")] = (
            f"--ray-address 127.0.0.1:{port}: no Ray cluster answers there"
        )
        cases[("--executor", "ray", "--ray-address", "nohost")] = "--ray-address 'nohost': expected host:port"
    for args, message in cases.items():
        t0 = time.perf_counter()
        assert main([*base, *args]) == 1, args
        err = capsys.readouterr().err
        assert message in err and len(err.strip().splitlines()) == 1, (args, err)
        assert time.perf_counter() - t0 < 10, args  # checked up front, not after a timeout
    assert not out.exists()


def test_shard_auto_reads_the_slurm_array_environment():
    def env(task, count, low=None, step=None):
        e = {"SLURM_ARRAY_TASK_ID": str(task), "SLURM_ARRAY_TASK_COUNT": str(count)}
        if low is not None:
            e["SLURM_ARRAY_TASK_MIN"] = str(low)
        if step is not None:
            e["SLURM_ARRAY_TASK_STEP"] = str(step)
        return e

    assert [parse_shard("auto", env(t, 4, 0)) for t in range(4)] == [(1, 4), (2, 4), (3, 4), (4, 4)]
    assert [parse_shard("auto", env(t, 4, 1)) for t in range(1, 5)] == [(1, 4), (2, 4), (3, 4), (4, 4)]
    assert parse_shard("auto", env(6, 4, 0, 2)) == (4, 4)  # --array=0-6:2
    with pytest.warns(UserWarning, match="one-task array .task 3. is the whole plan.*--shard i/n"):
        assert parse_shard("auto", env(3, 1, 3)) == (1, 1)  # sbatch --array=3 alone: every run
    assert parse_shard("2/3", {}) == (2, 3)
    for bad, message in (
        ({}, "not a SLURM array task"),
        (env(5, 4, 0), "not one of the 4 tasks"),
        (env(3, 4, 0, 2), "not one of the 4 tasks"),
        (env("x", 4), "are not numbers"),
    ):
        with pytest.raises(PredzooError, match=message):
            parse_shard("auto", bad)


def test_live_view_shows_each_state(data, registry, env):
    plan = tiny_plan(data, registry)
    records = [RunRecord.of(r, None) for r in plan.runs]
    records[0].state, records[0].progress = (
        "training",
        {"epoch": 1, "epochs": 3, "step": 4, "steps": 9, "loss": 2.5},
    )
    records[1].state, records[1].metrics, records[1].wall_s = "done", {"minADE_10": 1.234}, 61.0
    records[2].state = "evaluating"
    console = Console(file=io.StringIO(), record=True, width=200, force_terminal=True)
    view = LeaderboardView(records, console=console, live=True)
    console.print(view.render())
    text = console.export_text()
    assert "epoch 2/3 · step 4/9" in text and "loss 2.500" in text
    assert "minADE_10 1.234" in text and "1:01" in text and "evaluating" in text and "queued" in text
    assert "unknown decoder 'nosuch'" in text
    assert "1 done · 1 failed · 1 evaluating · 1 training · 1 queued" in text


# ------------------------------------------------------------------------------------------ Ray


@pytest.mark.slow
def test_ray_executor_gives_the_process_pools_numbers_reuses_and_reports_failures(
    full, data, registry, caches, tmp_path
):
    """A local Ray of 2 CPUs: the same metrics bit for bit, the same failures, finished runs reused."""
    pytest.importorskip("ray")
    from predzoo.leaderboard.ray_executor import RayExecutor

    _, pool_records, _, _ = full
    out = tmp_path / "ray"
    t0 = time.perf_counter()
    records = run_leaderboard(
        tiny_plan(data, registry),
        out,
        jobs=2,
        caches=caches,
        console=quiet(),
        live=False,
        executor=RayExecutor(None, cpus_per_run=1, num_cpus=2),
    )
    print(f"tiny leaderboard on Ray: {time.perf_counter() - t0:.1f} s")
    pool = {r.key: r for r in pool_records}
    assert [r.key for r in records] == [r.key for r in pool_records]
    for rec in records:
        assert rec.state == pool[rec.key].state, rec.name
        if rec.state == "done":
            assert rec.metrics == pool[rec.key].metrics, rec.name  # deterministic: bit for bit
            assert (Path(rec.run_dir) / "per_target.npz").is_file()
            assert (Path(rec.run_dir) / "events.jsonl").is_file()
    broken = next(r for r in records if r.name == "gat2-broken-seed0")
    assert "must match the size" in broken.error
    assert "Traceback" in (out / "runs" / broken.folder / "worker.log").read_text()
    # a rerun trains nothing that finished (only the failed run is tried again)
    again = run_leaderboard(
        tiny_plan(data, registry),
        out,
        caches=caches,
        console=quiet(),
        live=False,
        executor=RayExecutor(None, num_cpus=2),
    )
    assert all(r.reused for r in again if r.state == "done")
    assert {r.name for r in again if r.state == "failed"} == {r.name for r in records if r.state == "failed"}


def test_the_standard_and_short_budgets_train_three_seeds_with_a_cosine_schedule(
    env, data, fixture_root, registry, tmp_path, capsys
):
    base = ["leaderboard", "--registry", str(registry), "--dataroot", str(fixture_root), "--version", VERSION]
    base += ["--splits", ",".join(SPLITS), "--out", str(tmp_path / "lb"), "--tables", "decoder", "--dry-run"]
    assert main([*base, "--budget", "standard"]) == 0
    out = capsys.readouterr().out
    assert all(f"gat2-pgp-seed{s}" in out for s in range(3)) and "seed3" not in out
    assert main([*base, "--budget", "quick"]) == 0
    assert "seed1" not in capsys.readouterr().out
    assert main([*base, "--budget", "standard", "--seeds", "2"]) == 0
    out = capsys.readouterr().out
    assert "gat2-pgp-seed1" in out and "seed2" not in out
    assert main([*base, "--budget", "short"]) == 0
    assert "gat2-pgp-seed2" in capsys.readouterr().out
    for name, epochs in {"standard": (16, 44), "short": (8, 22)}.items():
        config = build_plan(data, budget=name, registry=ROOT / "registry.toml", extra_rows=[]).runs[0].config
        assert config["lr_schedule"] == "cosine"
        assert (config["pretrain_epochs"], config["finetune_epochs"]) == epochs


def test_a_run_finished_before_a_field_existed_counts_as_finished(tmp_path):
    from predzoo.leaderboard.plan import Run
    from predzoo.leaderboard.runner import read_finished
    from predzoo.run_config import RunConfig

    config = RunConfig(decoder="mtp").to_dict()
    run = Run("gat2", "mtp", 0, "k", config=config)
    old = {k: v for k, v in config.items() if k != "patience"}  # metrics.json of before early stopping
    (tmp_path / "metrics.json").write_text(json.dumps({"run": old, "metrics": {"minADE_10": 1.0}}))
    assert read_finished(run, tmp_path)["metrics"] == {"minADE_10": 1.0}
    other = Run("gat2", "mtp", 0, "k", config={**config, "patience": 4})
    assert read_finished(other, tmp_path) is None
    (tmp_path / "metrics.json").write_text(json.dumps({"run": {**old, "bogus": 1}, "metrics": {}}))
    assert read_finished(run, tmp_path) is None


def test_a_silent_worker_death_is_reported_as_such_not_with_an_earlier_attempts_lines(tmp_path):
    """A worker that dies before it can log leaves only its attempt's header: the error must not quote
    the header (or an earlier attempt's traceback) as if it were the cause."""
    from predzoo.leaderboard.runner import _tail

    log = tmp_path / "worker.log"
    log.write_text(
        "--- 2026-12-16 22:00:00 attempt of a-pgp-seed0 (forkserver)\n"
        "Traceback (most recent call last):\nValueError: old\n"
        "--- 2026-12-16 22:39:05 attempt of a-pgp-seed0 (forkserver)\n"
    )
    assert _tail(log).startswith("(nothing: the worker died before it could log")
    with log.open("a") as fh:
        fh.write("Traceback (most recent call last):\n  File x\nRuntimeError: new\n")
    assert _tail(log) == "Traceback (most recent call last): |   File x | RuntimeError: new"
    assert _tail(tmp_path / "missing.log") == "(no log)"


def test_run_keys_change_with_the_scene_config_of_the_caches(tmp_path, monkeypatch):
    from predzoo.scene_config import SceneConfig

    data = DataSpec(str(tmp_path), "v1.0-trainval", "train", "train_val", "val", "quick")
    before = build_plan(data, tables=["decoder"], budget="tiny", registry=ROOT / "registry.toml")
    monkeypatch.setattr(DataSpec, "scene", lambda self: SceneConfig(crop="pose"))
    after = build_plan(data, tables=["decoder"], budget="tiny", registry=ROOT / "registry.toml")
    pairs = list(zip(before.runs, after.runs, strict=True))
    assert pairs and all(a.digest == b.digest and a.key != b.key for a, b in pairs if a.config)


def test_an_encoder_option_at_its_default_leaves_run_keys_as_they_were(tmp_path):
    """``boundary_flag`` came after runs were keyed: off (its default) it is not in the key, so runs
    trained before it existed are found again; on, it makes another run."""
    data = DataSpec(str(tmp_path), "v1.0-trainval", "train", "train_val", "val", "quick")
    text = (ROOT / "registry.toml").read_text()

    def keys(flag: str | None) -> list[str]:
        path = tmp_path / f"registry-{flag}.toml"
        extra = f"[encoder.gat2]\nboundary_flag = {flag}\n" if flag else "[encoder.gat2]\n"
        path.write_text(text.replace("[encoder.gat2]\n", extra))
        return [r.key for r in build_plan(data, tables=["decoder"], budget="tiny", registry=path).runs]

    default = keys(None)
    assert keys("false") == default
    assert all(a != b for a, b in zip(keys("true"), default, strict=True))
