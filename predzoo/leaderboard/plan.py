"""What a leaderboard trains: its tables, their rows, and the distinct runs behind them.

A :class:`Plan` is built once from ``registry.toml`` (plus the rows plugins add) and the command line,
then drives everything else: which runs to train (each distinct encoder × decoder × seed once, however
many tables show it), which shard runs which, where each run lives and how the tables are drawn. It is
stored in ``runs.json`` so ``--merge`` can join shards without re-reading the registry.

Each run is keyed by :meth:`~predzoo.run_config.RunConfig.digest` *and* by what the digest does not
see: the resolved encoder and decoder presets and the data (dataroot, version, splits). A rerun with the
same key finds the finished run and never trains it again; an edited preset or another dataset gets a
new key and a new run folder.
"""

from __future__ import annotations

import dataclasses
import hashlib
import json
import os
import tempfile
import warnings
from collections.abc import Iterable, Mapping, Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

from predzoo.data.adapter import DEFAULT_DATASET
from predzoo.errors import PredzooError, did_you_mean
from predzoo.leaderboard_rows import LeaderboardRow, LeaderboardTable
from predzoo.pipeline import DataSource
from predzoo.registry import Presets, load_presets, registry_path
from predzoo.scene_config import SceneConfig

#: the paper's main columns (Tables 2 and 3) and diversity columns (Tables 4 and 5), accumulator keys.
MAIN_METRICS: tuple[str, ...] = ("minADE_5", "minADE_10", "MissRate_2_5", "MissRate_2_10", "OffRoadRate")
DIVERSITY_METRICS: tuple[str, ...] = ("lanes_10", "var_yaw_10", "var_speed_10", "var_acc_10")
#: more modes on more lanes, more spread: the paper reads its diversity tables as higher-is-better.
HIGHER_IS_BETTER = frozenset(DIVERSITY_METRICS)

#: the table every registered decoder gets a row in, with :data:`COMPARISON_ENCODER`.
COMPARISON_TABLE = "decoders"
#: the best encoder of paper Table 2, used for the comparison of every decoder.
COMPARISON_ENCODER = "gat2"
#: the row every other row of a table is compared with: the paper's full model (Table 2's last row)
FULL_MODEL = (COMPARISON_ENCODER, "pgp")
#: ``--tables`` words → table names of ``registry.toml`` (``all`` is every table).
TABLE_GROUPS: dict[str, tuple[str, ...]] = {
    "encoder": ("encoder_ablation",),
    "decoder": ("decoder_ablation",),
    "diversity": ("lateral_diversity", "longitudinal_diversity"),
    "decoders": (COMPARISON_TABLE,),
    "heads": ("heads",),
}


@dataclass(frozen=True)
class DataSpec:
    """The data every run of a leaderboard shares (stored in the plan, part of each run's key)."""

    dataroot: str
    version: str
    train: str
    select: str
    test: str
    #: the SUMO-town preset it was simulated from, or ``None`` for a user's dataroot.
    preset: str | None = None
    #: a dataset plugin's name (``nuscenes``, ``av2``); SUMO-town is written in either format.
    dataset: str = DEFAULT_DATASET

    @classmethod
    def of(cls, source: DataSource, preset: str | None = None) -> DataSpec:
        return cls(
            str(Path(source.dataroot).resolve()),
            source.version,
            source.train,
            source.select,
            source.test,
            preset,
            source.dataset,
        )

    def source(self) -> DataSource:
        return DataSource(
            Path(self.dataroot), self.version, self.train, self.select, self.test, dataset=self.dataset
        )

    @property
    def key(self) -> list[str]:
        """What of the data a run's key sees; the dataset's :meth:`~predzoo.data.adapter.DatasetAdapter.key_tag`
        where it has one, so the runs of a nuScenes leaderboard keep the keys (and folders) they had
        before datasets were plugins."""
        from predzoo.registry import get_dataset_cls

        key = [self.dataroot, self.version, *self.splits]
        tag = get_dataset_cls(self.dataset).key_tag()
        return key if tag is None else [*key, tag]

    def scene(self) -> SceneConfig:
        """The dataset's own scene config, which every run's caches are built with."""
        from predzoo.registry import get_dataset_cls

        return get_dataset_cls(self.dataset).default_scene()

    @property
    def splits(self) -> tuple[str, str, str]:
        return self.train, self.select, self.test


@dataclass(frozen=True)
class Run:
    """One distinct encoder × decoder × seed: trained once, shown in every table that lists it."""

    encoder: str
    decoder: str
    seed: int
    #: the run folder's key (see the module docstring).
    key: str
    #: the :class:`~predzoo.run_config.RunConfig` fields, or ``None`` when the row cannot be built.
    config: dict[str, Any] | None = None
    #: why the row cannot be built (an unknown preset, a bad option): the run is reported as failed.
    error: str | None = None
    #: ``RunConfig.digest()``.
    digest: str | None = None
    #: where the decoder and graph layer plugins come from.
    provenance: dict[str, Any] = field(default_factory=dict)

    @property
    def name(self) -> str:
        return f"{self.encoder}-{self.decoder}-seed{self.seed}"

    @property
    def folder(self) -> str:
        return f"{self.name}-{self.key}"

    @property
    def combo(self) -> tuple[str, str]:
        return self.encoder, self.decoder


@dataclass(frozen=True)
class Row:
    label: str
    encoder: str
    decoder: str
    #: the paper's value by metric key.
    paper: dict[str, float] = field(default_factory=dict)
    #: decoder presets chosen between on the model-selection split (see ``LeaderboardRow.choose``).
    choose: tuple[str, ...] = ()

    @property
    def combo(self) -> tuple[str, str]:
        return self.encoder, self.decoder

    @property
    def candidates(self) -> tuple[tuple[str, str], ...]:
        """Every combination this row trains: its own, or each one it chooses between."""
        return tuple((self.encoder, d) for d in self.choose) or (self.combo,)


@dataclass(frozen=True)
class Table:
    name: str
    caption: str
    metrics: tuple[str, ...]
    rows: tuple[Row, ...]
    source: str | None = None
    #: show the constant-velocity baseline as a reference row (the comparison table).
    baseline: bool = False

    @property
    def title(self) -> str:
        return f"{self.source} — {self.caption}" if self.source else self.caption


@dataclass(frozen=True)
class Plan:
    """Everything a leaderboard does, in the order it does it."""

    tables: tuple[Table, ...]
    runs: tuple[Run, ...]
    data: DataSpec
    budget: str
    seeds: tuple[int, ...]
    overrides: dict[str, Any]
    #: the registry the runs are built from: the user's, plus a preset for each plugin decoder that lacks one.
    registry_text: str
    device: str = "cpu"

    def runs_of(self, combo: tuple[str, str]) -> list[Run]:
        return [r for r in self.runs if r.combo == combo]

    def shard(self, index: int, count: int) -> list[Run]:
        """Shard ``index`` of ``count`` (1-based): every ``count``-th run, so shards are balanced and disjoint."""
        return [r for i, r in enumerate(self.runs) if i % count == index - 1]

    def identity(self) -> dict[str, Any]:
        """What must agree between shards for ``--merge``."""
        d = self.to_json()
        return {k: d[k] for k in ("tables", "runs", "data", "budget", "seeds", "overrides")}

    def to_json(self) -> dict[str, Any]:
        return {
            "tables": [dataclasses.asdict(t) for t in self.tables],
            "runs": [dataclasses.asdict(r) for r in self.runs],
            "data": dataclasses.asdict(self.data),
            "budget": self.budget,
            "seeds": list(self.seeds),
            "overrides": self.overrides,
            "registry_text": self.registry_text,
            "device": self.device,
        }

    @classmethod
    def from_json(cls, d: dict[str, Any]) -> Plan:
        tables = tuple(
            Table(
                t["name"],
                t["caption"],
                tuple(t["metrics"]),
                tuple(Row(**{**r, "choose": tuple(r.get("choose", ()))}) for r in t["rows"]),
                t.get("source"),
                t.get("baseline", False),
            )
            for t in d["tables"]
        )
        return cls(
            tables=tables,
            runs=tuple(Run(**r) for r in d["runs"]),
            data=DataSpec(**d["data"]),
            budget=d["budget"],
            seeds=tuple(d["seeds"]),
            overrides=dict(d["overrides"]),
            registry_text=d["registry_text"],
            device=d.get("device", "cpu"),
        )


def parse_shard(text: str, env: Mapping[str, str] | None = None) -> tuple[int, int]:
    """``"2/4"`` → (2, 4); ``"auto"`` → this SLURM array task's shard (:func:`slurm_shard`)."""
    if text.strip() == "auto":
        return slurm_shard(os.environ if env is None else env)
    try:
        i, n = (int(x) for x in text.split("/"))
    except ValueError:
        raise PredzooError(f"--shard takes i/n, e.g. 1/4; got {text!r}") from None
    if not 1 <= i <= n:
        raise PredzooError(f"--shard {text}: i must be between 1 and n")
    return i, n


def slurm_shard(env: Mapping[str, str]) -> tuple[int, int]:
    """(i, n) of a SLURM array task: its place among ``SLURM_ARRAY_TASK_COUNT`` tasks.

    The place, not the raw id, so ``--array=0-3``, ``--array=1-4`` and ``--array=0-6:2`` all give shards
    1..4 (``SLURM_ARRAY_TASK_MIN`` and ``SLURM_ARRAY_TASK_STEP`` are subtracted and divided out).
    """
    task, count = env.get("SLURM_ARRAY_TASK_ID"), env.get("SLURM_ARRAY_TASK_COUNT")
    if not task or not count:
        raise PredzooError(
            "--shard auto: not a SLURM array task (SLURM_ARRAY_TASK_ID and SLURM_ARRAY_TASK_COUNT are "
            "not set); run it under sbatch --array, or pass --shard i/n"
        )
    try:
        tid, n = int(task), int(count)
        low, step = int(env.get("SLURM_ARRAY_TASK_MIN") or 0), int(env.get("SLURM_ARRAY_TASK_STEP") or 1)
    except ValueError:
        raise PredzooError(
            f"--shard auto: SLURM_ARRAY_TASK_ID={task!r} / SLURM_ARRAY_TASK_COUNT={count!r} are not numbers"
        ) from None
    index, rest = divmod(tid - low, max(1, step))
    if rest or not 0 <= index < n:
        raise PredzooError(
            f"--shard auto: SLURM_ARRAY_TASK_ID={tid} is not one of the {n} tasks of the array "
            f"(min {low}, step {step}); a leaderboard's array must be one contiguous range"
        )
    if n == 1:  # most often one task of a larger array resubmitted alone, which would train every run
        warnings.warn(
            f"--shard auto in a one-task array (task {tid}) is the whole plan; to rerun shard i of an "
            "n-task array, pass --shard i/n",
            stacklevel=2,
        )
    return index + 1, n


# ------------------------------------------------------------------------------------------ tables


def _table(t: LeaderboardTable) -> Table:
    metrics = tuple(t.metrics) or MAIN_METRICS
    rows = tuple(Row(r.title, r.encoder, r.decoder, dict(r.paper), tuple(r.choose)) for r in t.rows)
    return Table(t.name, t.caption, metrics, rows, t.source)


def comparison_table(
    presets: Presets, tables: dict[str, Table], decoders: Sequence[str], encoder: str
) -> Table:
    """Every decoder preset of the registry, then every decoder plugin no preset uses, with ``encoder``.

    Labels and the paper's values come from the other tables' rows of the same combination.
    """
    names = list(presets.decoders)
    covered = set(names) | {p.plugin for p in presets.decoders.values()}
    names += [d for d in decoders if d not in covered]
    existing = tables.get(COMPARISON_TABLE)
    if existing is not None:  # plugin rows that name this table
        names += [r.decoder for r in existing.rows if r.encoder == encoder and r.decoder not in names]
    # labels from the decoder ablation first, then the diversity tables, then the rest
    prefer = [*TABLE_GROUPS["decoder"], *TABLE_GROUPS["diversity"]]
    ordered = sorted(tables.values(), key=lambda t: prefer.index(t.name) if t.name in prefer else len(prefer))
    rows = []
    for name in names:
        same = [r for t in ordered for r in t.rows if r.combo == (encoder, name)]
        paper: dict[str, float] = {}
        for r in same:
            paper.update({k: v for k, v in r.paper.items() if k not in paper})
        rows.append(Row(same[0].label if same else name, encoder, name, paper))
    if existing is not None:
        rows += [r for r in existing.rows if r.encoder != encoder]
    return Table(
        COMPARISON_TABLE,
        f"Every registered decoder with the {encoder} encoder",
        MAIN_METRICS + DIVERSITY_METRICS,
        tuple(rows),
        None,
        baseline=True,
    )


def select_tables(tables: dict[str, Table], words: Iterable[str]) -> list[Table]:
    """The tables ``--tables`` names (groups or table names), in registry order."""
    wanted: set[str] = set()
    choices = ["all", *TABLE_GROUPS, *tables]
    for word in words:
        if word == "all":
            wanted |= set(tables)
        elif word in TABLE_GROUPS:
            wanted |= set(TABLE_GROUPS[word])
        elif word in tables:
            wanted.add(word)
        else:
            raise PredzooError(
                f"--tables: unknown table '{word}' (choose from {', '.join(dict.fromkeys(choices))})"
                f"{did_you_mean(word, choices)}"
            )
    chosen = [t for name, t in tables.items() if name in wanted]
    if not chosen:
        raise PredzooError(
            f"--tables {','.join(words)} selects no table of the registry (has: {', '.join(tables)})"
        )
    return chosen


# ------------------------------------------------------------------------------------------ registry


def with_plugin_decoders(text: str, names: Iterable[str]) -> str:
    """``registry.toml`` text with an empty preset (the plugin's defaults) for each decoder plugin named."""
    extra = [
        f'\n[decoder.{n}]\ndescription = "decoder plugin {n} with its defaults (added by predzoo leaderboard)"\n'
        for n in names
    ]
    if not extra:
        return text
    return (
        text.rstrip("\n")
        + "\n\n# --- added by predzoo leaderboard: plugin decoders without a preset ---\n"
        + "".join(extra)
    )


def presets_from_text(text: str) -> Presets:
    """The presets of a registry text (a plan keeps the text its runs were built from)."""
    with tempfile.TemporaryDirectory() as tmp:
        path = Path(tmp) / "registry.toml"
        path.write_text(text)
        return load_presets(path)


# ------------------------------------------------------------------------------------------ runs


def _provenance(presets: Presets, encoder: str, decoder: str) -> dict[str, Any]:
    from predzoo.registry import get_component

    out: dict[str, Any] = {}
    for kind, name in (
        ("decoder", presets.decoder(decoder).plugin),
        ("graph_layer", presets.encoder(encoder).config.graph_layer),
    ):
        info = get_component(kind, name).plugin
        out[kind] = {
            "name": name,
            "plugin": info.name,
            "distribution": info.distribution,
            "version": info.version,
        }
    return out


#: EncoderConfig fields added after run keys were first written: one at its default is left out of the
#: key, so runs trained before the field existed are still found.
_ADDED_ENCODER_FIELDS = frozenset({"boundary_flag"})


def _encoder_key(config: Any) -> dict[str, Any]:
    defaults = {f.name: f.default for f in dataclasses.fields(config) if f.name in _ADDED_ENCODER_FIELDS}
    return {k: v for k, v in dataclasses.asdict(config).items() if k not in defaults or v != defaults[k]}


def _hash(payload: Any) -> str:
    return hashlib.sha256(json.dumps(payload, sort_keys=True, default=str).encode()).hexdigest()[:12]


def resolve_run(
    presets: Presets, data: DataSpec, encoder: str, decoder: str, seed: int, fields: dict[str, Any]
) -> Run:
    """The run of one combination; an unknown preset or a bad option becomes a run that failed to build.

    Its config has the dataset's horizon as ``train`` sets it from the cache (AV2: 60 future points), so
    the finished run's ``metrics.json`` holds this very config and is found again.
    """
    from predzoo.checkpoints import with_cache_horizon
    from predzoo.run_config import RunConfig

    try:
        if encoder not in presets.encoders:
            known = ", ".join(presets.encoders)
            raise PredzooError(
                f"unknown encoder preset '{encoder}' (known: {known}){did_you_mean(encoder, presets.encoders)}"
            )
        if decoder not in presets.decoders:
            raise PredzooError(
                f"unknown decoder '{decoder}': neither a decoder preset of registry.toml "
                f"({', '.join(presets.decoders)}) nor a registered decoder plugin"
                f"{did_you_mean(decoder, presets.decoders)}"
            )
        enc, dec = presets.encoder(encoder), presets.decoder(decoder)
        config = RunConfig.from_dict({**fields, "encoder": encoder, "decoder": decoder, "seed": seed})
        config = with_cache_horizon(config, data.scene().future_steps)
        provenance = _provenance(presets, encoder, decoder)
    except PredzooError as exc:
        key = _hash({"encoder": encoder, "decoder": decoder, "seed": seed, "unbuildable": True})
        return Run(encoder, decoder, seed, key, error=str(exc))
    digest = config.digest()
    key = _hash(
        {
            "digest": digest,
            "encoder": _encoder_key(enc.config),
            "decoder": {"plugin": dec.plugin, "options": dec.options},
            "data": data.key,
            # the caches' scene config (schema included): a run trained on samples built another way
            # is another run, never reused
            "scene": data.scene().digest(),
        }
    )
    return Run(encoder, decoder, seed, key, config.to_dict(), None, digest, provenance)


def build_plan(
    data: DataSpec,
    *,
    tables: Sequence[str] = ("all",),
    budget: str = "quick",
    seeds: int = 1,
    first_seed: int = 0,
    overrides: dict[str, Any] | None = None,
    registry: str | Path | None = None,
    extra_rows: list[LeaderboardRow] | None = None,
    comparison_encoder: str = COMPARISON_ENCODER,
    device: str = "cpu",
) -> Plan:
    """Read the registry (and plugin rows, unless ``extra_rows`` is given) and resolve every run.

    :param tables: ``--tables`` words: ``all``, a group of :data:`TABLE_GROUPS` or a table name.
    :param overrides: RunConfig fields set on top of the budget (epochs, ``train_samples``, ``eval_samples``, limits, ...).
    """
    from predzoo.registry import list_decoders, plugin_leaderboard_rows
    from predzoo.training.budgets import budget as budget_fields

    if seeds < 1:
        raise PredzooError(f"--seeds must be at least 1, got {seeds}")
    fields = {**budget_fields(budget), **(overrides or {})}
    path = registry_path(registry)
    presets = load_presets(path)
    text = path.read_text()
    rows = plugin_leaderboard_rows() if extra_rows is None else list(extra_rows)
    all_tables = {name: _table(t) for name, t in presets.tables(rows).items()}
    all_tables[COMPARISON_TABLE] = comparison_table(presets, all_tables, list_decoders(), comparison_encoder)
    chosen = select_tables(all_tables, tables)

    plugins = set(list_decoders())
    missing = dict.fromkeys(
        r.decoder
        for t in chosen
        for r in t.rows
        if r.decoder not in presets.decoders and r.decoder in plugins
    )
    text = with_plugin_decoders(text, missing)
    if missing:
        presets = presets_from_text(text)

    runs: dict[tuple[str, str, int], Run] = {}
    for table in chosen:
        for row in table.rows:
            for encoder, decoder in row.candidates:
                for k in range(seeds):
                    ident = (encoder, decoder, first_seed + k)
                    if ident not in runs:
                        runs[ident] = resolve_run(presets, data, *ident, fields)
    return Plan(
        tables=tuple(chosen),
        runs=tuple(runs.values()),
        data=data,
        budget=budget,
        seeds=tuple(range(first_seed, first_seed + seeds)),
        overrides=dict(overrides or {}),
        registry_text=text,
        device=device,
    )
