"""Ship a finished leaderboard's models: one checkpoint per row, a model card each, and check values.

``predzoo models ship --from LEADERBOARD`` writes a zoo folder (:mod:`predzoo.zoo`; by default the one
the package ships): for every row whose seeds all finished, the seed whose test ``minADE_10`` is nearest
the row's median, its ``best.pt`` without the optimiser's state, its card
(:mod:`~predzoo.leaderboard.model_card`), and its metrics on the check split
(:mod:`~predzoo.leaderboard.zoo_check`). It stages the zoo beside the target and moves it into place, and
never deletes or overwrites a file it did not write.
"""

from __future__ import annotations

import contextlib
import dataclasses
import json
import math
import os
import shutil
import statistics
from collections.abc import Callable, Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import torch

from predzoo import __version__
from predzoo.checkpoints import BEST, load_checkpoint, save_atomic
from predzoo.errors import PredzooError
from predzoo.files import refuse_links
from predzoo.leaderboard.model_card import model_card
from predzoo.leaderboard.outputs import found_in, load_output
from predzoo.leaderboard.plan import Plan, presets_from_text
from predzoo.leaderboard.results import RowResult, combo_targets, table_results
from predzoo.leaderboard.worker import read_json
from predzoo.leaderboard.zoo_check import (
    CHECK_MODEL,
    CHECK_TOLERANCE,
    CheckSplit,
    as_number,
    check_metrics,
    finite,
    split_facts,
)
from predzoo.model.predictor import Predictor
from predzoo.run_config import RunConfig
from predzoo.training.trainer import SELECT_METRIC
from predzoo.zoo import (
    FORMAT,
    INDEX,
    NAME,
    ShippedModel,
    Zoo,
    file_sha256,
    load_entry,
    model_files,
    read_zoo,
)

#: the metric whose row median picks the shipped seed
MEDIAN_METRIC = SELECT_METRIC
#: the checkpoint fields a shipped model keeps (the optimiser's and scheduler's state and the history stay)
KEPT = (
    "model",
    "run",
    "node_yaw",
    "epoch",
    "best_epoch",
    "best_metric",
    "model_description",
    "predzoo_version",
)
#: where ``ship`` stages a zoo before moving it into place, the file that marks that folder as predzoo's,
#: and the files of the package's own zoo folder
STAGING, STAGING_MARK, PACKAGE_FILES = ".ship", "predzoo-staging", ("__init__.py", "__pycache__")
#: the zoo's folders of model files
FILE_DIRS = ("weights", "cards")


def median_seed(values: dict[int, float]) -> int | None:
    """The seed whose value is nearest the median of the finite ones (a tie: the lower seed; with an
    even count the median is the mean of the middle two); None where no value is finite."""
    finite = [v for v in values.values() if math.isfinite(v)]
    if not finite:
        return None
    middle = statistics.median(finite)
    return min(values, key=lambda s: (abs(values[s] - middle) if math.isfinite(values[s]) else math.inf, s))


@dataclass
class _Candidate:
    """A finished row (its combination, the tables it appears in) on its way to the zoo."""

    result: RowResult
    rows: list[str]
    #: the paper's values over every row it stands for (Table 3 has its errors, Table 5 its σ²speed)
    paper: dict[str, float] = dataclasses.field(default_factory=dict)


def finished_rows(plan: Plan, records: Sequence[Any]) -> tuple[dict[tuple[str, str], _Candidate], list[str]]:
    """Every combination whose rows' seeds all finished, with the rows it stands for (a combination
    shows in several tables); and a line for each one left out, saying why."""
    targets = combo_targets(plan, records)
    combos: dict[tuple[str, str], _Candidate] = {}
    for table in plan.tables:
        for res in table_results(plan, table, records, targets):
            if not res.baseline:
                cand = combos.setdefault(res.row.combo, _Candidate(res, []))
                cand.rows.append(f"{table.caption}: {res.row.label}")
                for metric, value in res.row.paper.items():  # the first table that prints a value gives it
                    cand.paper.setdefault(metric, value)
    done = {combo: c for combo, c in combos.items() if c.result.status == "done"}
    left = [
        f"{e}-{d} ({len(c.result.metrics)} of {c.result.total} seeds finished; rows: {'; '.join(c.rows)})"
        for (e, d), c in combos.items()
        if (e, d) not in done
    ]
    return done, left


def ship(
    leaderboard: str | Path,
    out: str | Path,
    check: CheckSplit | Callable[[], CheckSplit],
    *,
    on_model: Callable[[str], None] | None = None,
) -> tuple[list[ShippedModel], list[str]]:
    """Write the zoo of ``leaderboard``'s finished rows into ``out``; returns the models and what was
    left out. ``out`` must be new, empty or a zoo predzoo wrote. ``check`` may be a function that makes
    the check split: it is called only once the leaderboard and ``out`` have passed their checks.

    Everything is written and checked in ``out/.ship`` first and moved into place at the end, the
    index last. A failure before the move leaves the old zoo as it was (and a new ``out`` not there);
    a move cut short leaves the staged index in ``.ship``, whose files the next ``ship`` counts as its
    own, so shipping again completes it. Of the old zoo's files only those its index listed are
    replaced or removed."""
    leaderboard, out = Path(leaderboard), Path(out)
    plan, records, _ = load_output(leaderboard)
    found_in(leaderboard, records)
    old = _check_out(out)
    candidates, left = finished_rows(plan, records)
    if not candidates:
        raise PredzooError(
            f"no row of {leaderboard} has all its seeds finished: nothing to ship ({out} is unchanged)"
        )
    if not isinstance(check, CheckSplit):
        check = check()
    presets = presets_from_text(plan.registry_text)
    sweep = read_json(leaderboard / "runs.json") or {}
    created, staging = not out.exists(), out / STAGING
    if staging.exists():
        shutil.rmtree(staging)  # an interrupted ship's: ``_check_out`` allows only a marked one
    staging.mkdir(parents=True)
    (staging / STAGING_MARK).write_text("a zoo that `predzoo models ship` is writing\n")
    try:
        entries: list[dict[str, Any]] = []
        for (encoder, decoder), cand in candidates.items():
            name = f"{encoder}-{decoder}"
            if not NAME.fullmatch(name):
                left.append(f"{name!r}: not a model name (letters, digits, _ . -), so not a file name either")
                continue
            if on_model is not None:
                on_model(name)
            done = [r for r in cand.result.records if r.metrics]
            seed = median_seed({r.seed: as_number(r.metrics.get(MEDIAN_METRIC)) for r in done})
            if seed is None:
                left.append(f"{name}: no seed has a finite test {MEDIAN_METRIC}")
                continue
            rec = next(r for r in done if r.seed == seed)
            if not rec.run_dir or not (Path(rec.run_dir) / BEST).is_file():
                left.append(
                    f"{name}: seed {seed}'s {BEST} is not in {leaderboard / 'runs' / rec.folder} (was it kept?)"
                )
                continue
            entries.append(_ship_one(name, cand, seed, Path(rec.run_dir), plan, presets, staging, check))
        if not entries:
            raise PredzooError(
                f"no finished row of {leaderboard} could ship (see above): nothing to ship ({out} is unchanged)"
            )
        index = _index(leaderboard, plan, sweep, check, entries)
        for e in entries:
            card = model_card(ShippedModel.from_json(e, staging), index["source"], index["check"])
            (staging / e["card"]).write_text(card)
        (staging / INDEX).write_text(json.dumps(index, indent=1, allow_nan=False) + "\n")
        read_zoo(staging)  # the index reads back before anything of the old zoo is touched
        _move_into_place(staging, out, entries, old)
    finally:
        shutil.rmtree(staging, ignore_errors=True)
        if created and out.is_dir() and not any(out.iterdir()):
            out.rmdir()
    return list(read_zoo(out).models), left


def _index(
    leaderboard: Path, plan: Plan, sweep: dict[str, Any], check: CheckSplit, entries: list[dict[str, Any]]
) -> dict[str, Any]:
    names = [e["name"] for e in entries]
    return {
        "format": FORMAT,
        "source": {
            "leaderboard": str(leaderboard),
            "data": dataclasses.asdict(plan.data),
            "budget": plan.budget,
            "seeds": list(plan.seeds),
            "overrides": plan.overrides,
            "commands": sweep.get("commands", []),
            "machines": sweep.get("machines", []),
            "synth": synth_facts(Path(plan.data.dataroot)),
            "predzoo_version": __version__,
        },
        "check": {
            **check.description,
            "model": CHECK_MODEL if CHECK_MODEL in names else names[0],
            "tolerance": CHECK_TOLERANCE,
        },
        "models": entries,
    }


def _move_into_place(staging: Path, out: Path, entries: list[dict[str, Any]], old: Zoo | None) -> None:
    """Rename the staged files into ``out``, the index last, then delete the old index's files that
    the new one no longer lists."""
    new = {rel for e in entries for rel in (e["weights"], e["card"])}
    for sub in FILE_DIRS:
        (out / sub).mkdir(exist_ok=True)
    for rel in sorted(new):
        os.replace(staging / rel, out / rel)
    os.replace(staging / INDEX, out / INDEX)
    for m in old.models if old else ():
        for rel in (m.weights, m.card):
            if rel not in new:
                (out / rel).unlink(missing_ok=True)


def _check_out(out: Path) -> Zoo | None:
    """The zoo ``out`` holds (None for a new or empty folder); anything else there (a user's files, an
    index predzoo cannot read, a file its index does not list, a ``.ship`` predzoo did not mark, a link
    where it writes) is refused. Files a cut-short ship staged count as the zoo's."""
    if not out.exists():
        return None
    if not out.is_dir():
        raise PredzooError(f"--out {out} is a file, not a folder")
    refuse_links(out, [INDEX, *FILE_DIRS, STAGING])
    for sub in FILE_DIRS:
        refuse_links(out / sub, ["*"])
    staging = out / STAGING
    if staging.exists() and not (staging / STAGING_MARK).is_file():
        raise PredzooError(f"--out {out} holds a {STAGING} that predzoo did not write; pick a new folder")
    old = None
    if (out / INDEX).is_file():
        try:
            old = read_zoo(out)
        except PredzooError as exc:
            raise PredzooError(
                f"--out {out} holds a {INDEX} that is not a zoo index ({exc}); pick a new folder"
            ) from exc
    listed = {rel for m in (old.models if old else ()) for rel in (m.weights, m.card)}
    if (staging / INDEX).is_file():
        # (an index cut short while written cannot be read, but then no file of it was moved yet)
        with contextlib.suppress(PredzooError):
            listed |= {rel for m in read_zoo(staging).models for rel in (m.weights, m.card)}
    foreign = [
        f"{sub}/{p.name}"
        for sub in FILE_DIRS
        if (out / sub).is_dir()
        for p in (out / sub).iterdir()
        if f"{sub}/{p.name}" not in listed
    ]
    foreign += [
        p.name for p in out.iterdir() if p.name not in (INDEX, "weights", "cards", STAGING, *PACKAGE_FILES)
    ]
    if foreign:
        more = ", …" if len(foreign) > 1 else ""
        raise PredzooError(
            f"--out {out} holds files that are not its zoo's ({sorted(foreign)[0]}{more}); pick a new folder"
        )
    return old


def _ship_one(
    name: str,
    cand: _Candidate,
    seed: int,
    run_dir: Path,
    plan: Plan,
    presets: Any,
    out: Path,
    check: CheckSplit,
) -> dict[str, Any]:
    """Strip one run's ``best.pt`` into the zoo, check that it predicts as the run did, and describe it."""
    ckpt = load_checkpoint(run_dir / BEST)
    try:
        run = RunConfig.from_dict(ckpt["run"])
        parameters, best_epoch = int(ckpt["model_description"]["parameters"]), int(ckpt["best_epoch"])
        metrics = json.loads((run_dir / "metrics.json").read_text())
        test_metrics = dict(metrics["metrics"])
    except (KeyError, TypeError, ValueError, OSError, PredzooError) as exc:
        raise PredzooError(f"{name}: {run_dir} is not a finished run predzoo can ship ({exc!r})") from exc
    weights, card = model_files(name)
    for sub in FILE_DIRS:
        (out / sub).mkdir(exist_ok=True)
    kept = {k: ckpt[k] for k in KEPT if k in ckpt}
    kept["shipped_from"] = run_dir.name
    save_atomic(kept, out / weights)
    res = cand.result
    seeds = sorted(r.seed for r in res.records if r.metrics)
    entry = {
        "name": name,
        "encoder": res.row.encoder,
        "decoder": res.row.decoder,
        "seed": seed,
        "seeds": seeds,
        "selection": f"of seeds {', '.join(map(str, seeds))}, the one whose test {MEDIAN_METRIC} is nearest"
        " the row's median",
        "rows": cand.rows,
        "parameters": parameters,
        "best_epoch": best_epoch,
        "epochs": run.epochs,
        "budget": plan.budget,
        "run": ckpt["run"],
        "architecture": ckpt["model_description"],
        "metrics": test_metrics,
        "row_mean": _row_means(res),
        "row_half_width": {m: res.half_width(m) for m in test_metrics},
        "check_metrics": {},
        "weights": weights,
        "sha256": file_sha256(out / weights),
        "card": card,
        "facts": {
            "descriptions": {
                "encoder": _description(presets.encoders, res.row.encoder),
                "decoder": _description(presets.decoders, res.row.decoder),
            },
            "paper": dict(cand.paper),
            "test": {"split": plan.data.test, "samples": metrics.get("samples"), "scenes": _scenes(res)},
            "splits": _splits(run_dir),
            "threads": (read_json(run_dir / "spec.json") or {}).get("threads"),
            "best_metric": float(ckpt["best_metric"]) if finite(ckpt.get("best_metric")) else None,
            "from_run": run_dir.name,
        },
    }
    shipped_model, _ = load_entry(ShippedModel.from_json(entry, out))
    if not _is_trained_model(shipped_model, ckpt):
        raise PredzooError(
            f"{name}: the shipped model is not the one {run_dir / BEST} describes (configs or weights differ)"
        )
    entry["check_metrics"] = check_metrics(shipped_model, seed, check)
    bad = [k for k, v in entry["check_metrics"].items() if not finite(v)]
    if bad:
        raise PredzooError(
            f"{name}: its {bad[0]} on the check split is not finite; such a model is not shipped"
        )
    return entry


def _is_trained_model(model: Predictor, ckpt: dict[str, Any]) -> bool:
    """Whether ``model`` has the configs the checkpoint records of the model it trained, and bit for bit
    its weights (the run's registry may differ from today's, so the checkpoint is the reference)."""
    own, theirs = model.state_dict(), ckpt["model"]
    mine, recorded = model.describe(), dict(ckpt["model_description"])
    recorded["stage"] = mine["stage"]  # the stage it was in when the checkpoint was written
    return (
        mine == recorded and own.keys() == theirs.keys() and all(torch.equal(own[k], theirs[k]) for k in own)
    )


def synth_facts(dataroot: Path) -> dict[str, Any]:
    """What SUMO-town's stamp in ``dataroot`` says of it (preset, seed, scenes per split); empty for
    a dataroot SUMO-town did not write."""
    stamp = read_json(dataroot / "predzoo-synth.json") or {}
    keep = ("generator", "generator_version", "preset", "seed", "maps", "counts")
    return {k: stamp[k] for k in keep if k in stamp}


def _description(presets: dict[str, Any], name: str) -> str:
    return presets[name].description if name in presets else ""


def _row_means(res: RowResult) -> dict[str, float | None]:
    """The mean of each metric over the row's seeds; None where a seed's value is not finite."""
    keys = [k for k in res.metrics[0] if all(k in m for m in res.metrics)]
    means = {k: sum(as_number(m[k]) for m in res.metrics) / len(res.metrics) for k in keys}
    return {k: v if math.isfinite(v) else None for k, v in means.items()}


def _scenes(res: RowResult) -> int | None:
    for per in res.per_target:
        if per is not None and getattr(per, "scenes", None) is not None:
            return len(set(per.scenes))
    return None


def _splits(run_dir: Path) -> dict[str, dict[str, Any]]:
    """Each split the run used (train, select, test): its name, samples and digests, from the caches."""
    spec = read_json(run_dir / "spec.json") or {}
    data, caches = spec.get("data", {}), spec.get("caches", {})
    out = {}
    for role in ("train", "select", "test"):
        out[role] = {"split": data.get(role), **split_facts(caches[role])} if role in caches else {}
    return out
