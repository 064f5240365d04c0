"""Ship a finished leaderboard's models: one checkpoint per row, a model card each, and check values.

``predzoo models ship --from LEADERBOARD`` writes a zoo folder (:mod:`predzoo.zoo`; by default the one
the package ships): for every row whose seeds all finished, the seed whose test ``minADE_10`` is nearest
the row's median, its ``best.pt`` without the optimiser's state, its card, and its metrics on a small
fixed split (the SUMO-town ``tiny`` preset's ``val``, simulated deterministically), which
:func:`recheck` compares at :data:`CHECK_TOLERANCE` so that a change anywhere between the data and the
metrics that moves a number is seen.
"""

from __future__ import annotations

import contextlib
import dataclasses
import json
import math
import os
import shlex
import shutil
import statistics
from collections.abc import Callable, Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import torch

from predzoo import __version__
from predzoo.checkpoints import BEST, load_checkpoint, save_atomic
from predzoo.data.adapter import DEFAULT_DATASET
from predzoo.data.manifest import read_manifest
from predzoo.errors import PredzooError
from predzoo.evaluation.metrics import json_metrics
from predzoo.files import refuse_links
from predzoo.leaderboard.outputs import found_in, load_output
from predzoo.leaderboard.plan import Plan, presets_from_text
from predzoo.leaderboard.results import RowResult, combo_targets, table_results
from predzoo.leaderboard.worker import read_json
from predzoo.model.predictor import Predictor
from predzoo.pipeline import SUMO_VERSION, DataSource, ensure_cache, scoring_maps, sumo_town
from predzoo.run_config import RunConfig
from predzoo.training.budgets import budget
from predzoo.training.trainer import SELECT_METRIC
from predzoo.zoo import (
    FORMAT,
    INDEX,
    NAME,
    ShippedModel,
    Zoo,
    file_sha256,
    is_number,
    load_entry,
    load_shipped,
    model_files,
    read_zoo,
)

#: the split every shipped model is re-scored on: small, and made the same way on every machine
CHECK_PRESET, CHECK_SEED = "tiny", 0
#: how far a re-scored metric may move from its stored value before the check fails
CHECK_TOLERANCE = 1e-6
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
#: the model CI re-scores, where the zoo has it (else its first): the paper's full model
CHECK_MODEL = "gat2-pgp"
#: where ``ship`` stages a zoo before moving it into place, the file that marks that folder as predzoo's,
#: and the files of the package's own zoo folder
STAGING, STAGING_MARK, PACKAGE_FILES = ".ship", "predzoo-staging", ("__init__.py", "__pycache__")
#: the zoo's folders of model files
FILE_DIRS = ("weights", "cards")


@dataclass(frozen=True)
class CheckSplit:
    """A small split, its dataroot (for the map metrics) and its prepared cache."""

    source: DataSource
    cache: Path
    #: how it was made, for the index: preset, seed, split, samples, digests
    description: dict[str, Any]


def check_split(
    workers: int = 2,
    progress: Callable[[str, float], None] | None = None,
    dataroot: str | Path | None = None,
) -> CheckSplit:
    """The SUMO-town ``tiny`` preset's ``val``, cached under ``$PREDZOO_HOME``; simulated there on first
    use unless ``dataroot`` is that preset's seed-0 dataroot already."""
    if dataroot is not None:
        source = DataSource(Path(dataroot), SUMO_VERSION)
    else:
        source = sumo_town(CHECK_PRESET, CHECK_SEED, progress)
    cache = ensure_cache(source, source.test, workers=workers)
    description = {"preset": CHECK_PRESET, "seed": CHECK_SEED, "split": source.test, **split_facts(cache)}
    return CheckSplit(source, cache, description)


def split_facts(cache: str | Path) -> dict[str, Any]:
    """Samples and digests of a prepared cache, from its manifest (empty where it is not there)."""
    try:
        manifest = read_manifest(cache)
    except PredzooError:
        manifest = None
    if not manifest:
        return {}
    key = manifest["key"]
    return {
        "samples": sum(int(s.get("samples", 0)) for s in manifest["shards"].values()),
        "tokens_digest": key.get("tokens_digest"),
        "scene_config_digest": key.get("config_digest"),
    }


def check_metrics(model: Predictor, seed: int, check: CheckSplit) -> dict[str, float | None]:
    """``model``'s metrics on the check split, by the scoring loop of ``run`` and ``evaluate``."""
    from predzoo.data.dataset import CacheDataset
    from predzoo.evaluation.scoring import score

    dataset = CacheDataset(check.cache)
    adapter, maps = scoring_maps(check.source, dataset.config)
    return json_metrics(score(model, dataset, seed, adapter=adapter, maps=maps, baseline=False).metrics)


def metric_changes(
    stored: dict[str, float | None], now: dict[str, float | None], tolerance: float = CHECK_TOLERANCE
) -> list[str]:
    """Each metric that moved more than ``tolerance``, appeared, vanished or is not finite now, with
    both values: a NaN (JSON's None) never passes, not even beside a stored NaN."""
    out = []
    for name in sorted(set(stored) | set(now)):
        a, b = stored.get(name, "absent"), now.get(name, "absent")
        if not _finite(b):
            out.append(f"{name}: stored {a!r}, now {b!r} (not a finite number)")
        elif isinstance(a, float | int) and isinstance(b, float | int):
            if abs(a - b) > tolerance:
                out.append(f"{name}: stored {a!r}, now {b!r} (moved {b - a:+.3g})")
        else:
            out.append(f"{name}: stored {a!r}, now {b!r}")
    return out


def _finite(value: Any) -> bool:
    return is_number(value) and math.isfinite(value)


def _number(value: Any) -> float:
    """A stored metric as a float: None (how JSON keeps a NaN) and anything not a number are NaN."""
    return float(value) if _finite(value) else math.nan


def recheck(name: str, check: CheckSplit, folder: str | Path | None = None) -> list[str]:
    """Re-score the shipped model ``name`` on ``check`` and say which stored check values moved, at
    :data:`CHECK_TOLERANCE` (never a looser one an index states)."""
    zoo = read_zoo(folder)
    entry = zoo.get(name)
    model, _ = load_shipped(name, folder)
    data = [
        f"check split {k}: stored {zoo.check.get(k)!r}, now {check.description.get(k)!r} (its data changed)"
        for k in ("samples", "tokens_digest", "scene_config_digest")
        if zoo.check.get(k) != check.description.get(k)
    ]
    return data + metric_changes(entry.check_metrics, check_metrics(model, entry.seed, check))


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


def finished_rows(plan: Plan, records: Sequence[Any]) -> tuple[dict[tuple[str, str], _Candidate], list[str]]:
    """Every combination whose rows' seeds all finished, with the rows it stands for (a combination
    shows in several tables); and a line for each one left out, saying why."""
    targets = combo_targets(plan, records)
    combos: dict[tuple[str, str], _Candidate] = {}
    for table in plan.tables:
        for res in table_results(plan, table, records, targets):
            if not res.baseline:
                combos.setdefault(res.row.combo, _Candidate(res, [])).rows.append(
                    f"{table.caption}: {res.row.label}"
                )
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
            seed = median_seed({r.seed: _number(r.metrics.get(MEDIAN_METRIC)) for r in done})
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
            "paper": dict(res.row.paper),
            "test": {"split": plan.data.test, "samples": metrics.get("samples"), "scenes": _scenes(res)},
            "splits": _splits(run_dir),
            "threads": (read_json(run_dir / "spec.json") or {}).get("threads"),
            "best_metric": float(ckpt["best_metric"]) if _finite(ckpt.get("best_metric")) else None,
            "from_run": run_dir.name,
        },
    }
    shipped_model, _ = load_entry(ShippedModel.from_json(entry, out))
    if not _is_trained_model(shipped_model, ckpt):
        raise PredzooError(
            f"{name}: the shipped model is not the one {run_dir / BEST} describes (configs or weights differ)"
        )
    entry["check_metrics"] = check_metrics(shipped_model, seed, check)
    bad = [k for k, v in entry["check_metrics"].items() if not _finite(v)]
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


def _synth_line(synth: dict[str, Any]) -> str:
    if "seed" not in synth:
        return ""
    counts = synth.get("counts", {})
    scenes = ", ".join(f"{v.get('scenes')} `{k}`" for k, v in counts.items() if isinstance(v, dict))
    return f", seed {synth['seed']}" + (f" (scenes: {scenes})" if scenes else "")


def _description(presets: dict[str, Any], name: str) -> str:
    return presets[name].description if name in presets else ""


def _row_means(res: RowResult) -> dict[str, float | None]:
    """The mean of each metric over the row's seeds; None where a seed's value is not finite."""
    keys = [k for k in res.metrics[0] if all(k in m for m in res.metrics)]
    means = {k: sum(_number(m[k]) for m in res.metrics) / len(res.metrics) for k in keys}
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


# ------------------------------------------------------------------------------------------ cards


def retrain_command(model: ShippedModel, source: dict[str, Any]) -> tuple[str, list[str]]:
    """The command line that trains ``model`` again, and the run fields it cannot set (where any)."""
    data = source.get("data", {})
    run = RunConfig.from_dict(model.run)
    flags = ["predzoo", "run", "--encoder", model.encoder, "--decoder", model.decoder]
    flags += ["--budget", model.budget, "--seed", str(model.seed)]
    if data.get("preset"):
        flags += ["--preset", data["preset"]]
    else:
        flags += ["--dataroot", data.get("dataroot", "DATAROOT")]
        flags += ["--version", data["version"]] if data.get("version") else []
        flags += ["--splits", ",".join(data.get(k, "") for k in ("train", "select", "test"))]
    flags += ["--dataset", data.get("dataset", DEFAULT_DATASET)]
    planned = RunConfig.from_dict(
        {"encoder": model.encoder, "decoder": model.decoder, "seed": model.seed, **budget(model.budget)}
    ).to_dict()
    flag_of = {
        "pretrain_epochs": "--pretrain-epochs",
        "finetune_epochs": "--finetune-epochs",
        "patience": "--patience",
        "batch_size": "--batch-size",
        "lr": "--lr",
        "optimizer": "--optimizer",
        "lr_schedule": "--lr-schedule",
        "lr_step_epochs": "--lr-step-epochs",
        "train_samples": "--train-samples",
        "eval_samples": "--eval-samples",
        "init_from": "--init-from",
    }
    unset = []
    for k, v in run.to_dict().items():
        if k in ("num_workers", "future_steps") or planned.get(k) == v:
            continue
        if k in flag_of:
            flags += [flag_of[k], str(v)]
        else:
            unset.append(k)
    threads = model.facts.get("threads")
    line = shlex.join(flags)
    return (f"OMP_NUM_THREADS={threads} {line}" if threads else line), unset


#: the roles of a run's three splits, as a card names them
ROLES = {"train": "training", "select": "model selection (best epoch)", "test": "test (the figures below)"}


def _limits(model: ShippedModel, data: dict[str, Any]) -> list[str]:
    """What the card says the model is not, by what it was trained on."""
    tune = (
        f"`predzoo train --init-from {model.name} --encoder {model.encoder} --decoder {model.decoder}"
        " --train-cache … --val-cache … --out …`"
    )
    if data.get("preset"):
        return [
            "- It was not trained on real nuScenes or Argoverse 2: SUMO-town is simulated traffic on SUMO-built"
            " towns, so its figures are not comparable with the paper's, and it has not seen real drivers. To"
            f" use it on real data, fine-tune it: {tune}.",
        ]
    return [
        f"- It has seen only `{data.get('dataroot')}`'s `{data.get('train')}` split; its figures hold for"
        f" `{data.get('test')}` of the same data. To adapt it to other data, fine-tune it: {tune}.",
    ]


def _threads(count: int | None) -> str:
    return "torch's default threads" if not count else f"{count} torch thread" + ("s" if count > 1 else "")


def _value(x: float | None) -> str:
    return "–" if x is None or not math.isfinite(x) else f"{x:.3f}"


def model_card(model: ShippedModel, source: dict[str, Any], check: dict[str, Any]) -> str:
    """The model card of ``model``: what it is, its data, recipe, figures, limits and how to retrain it."""
    facts = model.facts
    data = source.get("data", {})
    run = RunConfig.from_dict(model.run)
    desc = facts.get("descriptions", {})
    preset = data.get("preset")
    where = f"SUMO-town (preset `{preset}`, simulated by predzoo)" if preset else f"`{data.get('dataroot')}`"
    test = facts.get("test", {})
    lines = [
        f"# {model.name}: the `{model.decoder}` decoder on the `{model.encoder}` encoder",
        "",
        f"Generated by `predzoo models ship` from the leaderboard `{source.get('leaderboard')}`; do not"
        ' edit by hand. Load it with `predzoo.from_pretrained("' + model.name + '")` or'
        f" `predzoo evaluate --model {model.name} --cache CACHE`.",
        "",
        "## What it is",
        "",
        f"- Encoder `{model.encoder}`: {desc.get('encoder') or 'see registry.toml'}.",
        f"- Decoder `{model.decoder}`: {desc.get('decoder') or 'see registry.toml'}.",
        f"- {model.parameters:,} parameters; it predicts {model.architecture.get('decoder_config', {}).get('num_modes', 'K')}"
        " trajectories with probabilities per target, in the target agent's frame.",
        f"- Seed {model.seed}: {model.selection}.",
        "- It stands for the leaderboard rows " + "; ".join(f"“{r}”" for r in model.rows) + ".",
        "",
        "## Data",
        "",
        f"Trained on {where}{_synth_line(source.get('synth', {}))}, in the {data.get('dataset', DEFAULT_DATASET)}"
        f" format (`{data.get('version')}`).",
        "",
        "| split | role | samples | tokens digest | scene-config digest |",
        "|---|---|---:|---|---|",
    ]
    for role, label in ROLES.items():
        s = facts.get("splits", {}).get(role, {})
        lines.append(
            f"| `{s.get('split', data.get(role, '?'))}` | {label} | {s.get('samples', '–')} |"
            f" `{s.get('tokens_digest', '–')}` | `{s.get('scene_config_digest', '–')}` |"
        )
    lines += [
        "",
        "## Recipe",
        "",
        f"- Budget `{model.budget}`: {run.schedule_summary()}.",
        f"- Selected epoch: {model.best_epoch} (counting from 0) of {model.epochs}, the lowest {SELECT_METRIC}"
        f" on the model-selection split ({_value(facts.get('best_metric'))}).",
        f"- Trained with {_threads(facts.get('threads'))}, on the CPU, by a sweep that ran on"
        f" {', '.join(source.get('machines', [])) or 'an unrecorded machine'}.",
        "",
        f"## Metrics on `{test.get('split')}`",
        "",
        f"{test.get('samples', '?')} targets in {test.get('scenes', '?')} scenes. The row's interval is the 95 %"
        f" interval over its {len(model.seeds)} seed{'s' if len(model.seeds) != 1 else ''} and the"
        " scene-clustered test targets, as the"
        " leaderboard computes it.",
        "",
        "| metric | this model | row mean ± 95 % | paper (real nuScenes) |",
        "|---|---:|---:|---:|",
    ]
    paper = facts.get("paper", {})
    for name, value in model.metrics.items():
        mean, half = model.row_mean.get(name), model.row_half_width.get(name)
        row = _value(mean) + (f" ± {half:.3f}" if half is not None and math.isfinite(half) else "")
        lines.append(
            f"| {name} | {_value(value)} | {row} | {_value(paper.get(name)) if name in paper else ''} |"
        )
    command, unset = retrain_command(model, source)
    lines += [
        "",
        "## What it is not",
        "",
        *_limits(model, data),
        "- It is a research baseline, not a component tested for safety.",
        "",
        "## Retrain it",
        "",
        "On the same kind of CPU, with the pinned versions of `constraints.txt`, this trains the same weights"
        " bit for bit (the thread count is part of the recipe: it changes how sums split):",
        "",
        "```",
        command,
        "```",
    ]
    if unset:
        lines += [
            "",
            f"It also needs run fields no flag sets: {', '.join(unset)} (see `{model.name}`'s `run`).",
        ]
    lines += [
        "",
        "## Check values",
        "",
        f"Its metrics on SUMO-town `{check.get('preset')}` (seed {check.get('seed')}) `{check.get('split')}`"
        f" ({check.get('samples', '?')} targets, tokens digest `{check.get('tokens_digest', '–')}`)."
        f" `predzoo models check {model.name}` re-scores it and compares every metric with these values at"
        f" {check.get('tolerance', CHECK_TOLERANCE):g}; CI does so for `{check.get('model')}`:",
        "",
        "| metric | value |",
        "|---|---:|",
        *(f"| {k} | {v!r} |" for k, v in model.check_metrics.items()),
        "",
        f"Weights: `{model.weights}` (SHA-256 `{model.sha256}`), from the run `{facts.get('from_run')}`;"
        f" shipped by predzoo {source.get('predzoo_version', __version__)}.",
        "",
    ]
    return "\n".join(lines)
