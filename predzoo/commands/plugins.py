"""``predzoo plugins``: what is registered, where it comes from, and how big each combination is."""

from __future__ import annotations

import argparse
import json
import warnings
from typing import Any

from rich.console import Console
from rich.markup import escape
from rich.table import Table

from predzoo.registry import catalog, get_plugin_manager, list_components
from predzoo.registry.plugin_manager import PluginWarning


def add_parser(subparsers: argparse._SubParsersAction) -> None:
    parser = subparsers.add_parser(
        "plugins",
        help="list registered decoders, graph layers and datasets",
        description="List every registered component with the plugin and distribution that provides it.",
    )
    parser.add_argument("--json", action="store_true", help="print machine-readable JSON instead of a table")
    parser.add_argument(
        "--params", action="store_true", help="add parameter counts of every encoder x decoder preset pair"
    )
    parser.add_argument(
        "--requirements", action="store_true", help="print dist==version for each third-party plugin and exit"
    )
    parser.add_argument("--registry", default=None, help="registry.toml to read presets from (for --params)")
    parser.set_defaults(func=run)


def component_rows() -> list[dict[str, Any]]:
    """One dict per component, per component set aside by a name clash (``status`` ``clash``) and per
    plugin that failed (``status`` ``failed``), sorted by kind, then name; failures last."""
    with warnings.catch_warnings():
        warnings.simplefilter("ignore", PluginWarning)  # each problem is a row of the listing instead
        cat = catalog(get_plugin_manager())
    listed = [(c, "ok", None) for c in list_components(pm=get_plugin_manager())]
    listed += [(clash.component, "clash", clash.message) for clash in cat.clashes]
    listed.sort(key=lambda item: (item[0].kind, item[0].name, item[1] != "ok"))
    rows = [
        {
            "name": c.name,
            "kind": c.kind,
            "distribution": c.plugin.distribution,
            "version": c.plugin.version,
            "module": c.cls.__module__,
            "class": c.cls.__qualname__,
            "plugin": c.plugin.name,
            "builtin": c.plugin.builtin,
            "status": status,
            "error": error,
        }
        for c, status, error in listed
    ]
    rows += [
        {
            "name": f.name,
            "kind": "failed",
            "distribution": f.distribution,
            "version": f.version,
            "module": f.module,
            "class": None,
            "plugin": f.name,
            "builtin": f.builtin,
            "status": "failed",
            "error": f.error,
        }
        for f in cat.problems
    ]
    return rows


def parameter_parts(registry: str | None = None) -> dict[str, dict[str, tuple[int, int] | str]]:
    """``{encoder preset: {decoder preset: (encoder's, decoder's trainable parameters)}}``; a failing
    build gives its error."""
    from predzoo.errors import PredzooError
    from predzoo.registry import build_predictor, load_presets

    presets = load_presets(registry)
    parts: dict[str, dict[str, tuple[int, int] | str]] = {}
    for enc in presets.encoders:
        parts[enc] = {}
        for dec in presets.decoders:
            try:
                model = build_predictor(enc, dec, registry=presets)
            except (PredzooError, ValueError, TypeError) as exc:
                parts[enc][dec] = f"error: {exc}"
                continue
            own = _trainable(model.encoder)
            parts[enc][dec] = (own, model.num_parameters() - own)  # the rest: the decoder's
    return parts


def _trainable(module: Any) -> int:
    return sum(p.numel() for p in module.parameters() if p.requires_grad)


def parameter_counts(registry: str | None = None) -> dict[str, dict[str, int | str]]:
    """``{encoder preset: {decoder preset: trainable parameters}}``; a failing build gives its error."""
    return _totals(parameter_parts(registry))


def _totals(parts: dict[str, dict[str, tuple[int, int] | str]]) -> dict[str, dict[str, int | str]]:
    return {
        enc: {dec: v if isinstance(v, str) else sum(v) for dec, v in by.items()} for enc, by in parts.items()
    }


def preset_sample_counts(registry: str | None = None) -> dict[str, dict[str, int]]:
    """``{decoder preset: {"train": S, "eval": S}}`` for the presets whose decoder samples."""
    from predzoo.registry import get_decoder_cls, load_presets

    out = {}
    for name, preset in load_presets(registry).decoders.items():
        config = get_decoder_cls(preset.plugin).make_config(**preset.options)
        if hasattr(config, "train_samples"):
            out[name] = {"train": config.train_samples, "eval": config.eval_samples}
    return out


def run(args: argparse.Namespace) -> int:
    rows = component_rows()
    if args.requirements:
        seen = sorted(
            {(r["distribution"], r["version"]) for r in rows if not r["builtin"] and r["distribution"]}
        )
        for dist, version in seen:
            print(f"{dist}=={version}")
        return 0
    parts = parameter_parts(args.registry) if args.params else None
    samples = preset_sample_counts(args.registry) if args.params else None
    if args.json:
        params = None if parts is None else _totals(parts)
        extra = {"parameters": params, "samples": samples} if params else {}
        print(json.dumps({"components": rows, **extra}, indent=2))
        return 0
    console = Console()
    table = Table(title="predzoo plugins")
    for column in ("Name", "Kind", "Distribution", "Version"):
        table.add_column(column)
    table.add_column("Module", overflow="fold")  # wrapped, not cut, in a narrow terminal
    for r in rows:
        kind = r["kind"].replace("_", " ")
        where = (r["distribution"] or "", r["version"] or "")
        if r["status"] == "ok":
            table.add_row(r["name"], kind, *where, r["module"])
        else:
            kind = kind if r["status"] == "failed" else f"{kind} (clash)"
            table.add_row(r["name"], kind, *where, escape(r["error"] or ""), style="red")
    console.print(table)
    if parts:
        for table in parameter_tables(parts, samples or {}):
            console.print(table)
    return 0


def _count_cell(values: set[int]) -> str:
    return f"{min(values):,}" if len(values) == 1 else f"{min(values):,}–{max(values):,}"


def parameter_tables(
    parts: dict[str, dict[str, tuple[int, int] | str]], samples: dict[str, dict[str, int]]
) -> list[Table]:
    """The encoders' and the decoders' parameter counts as two narrow tables (a model has its encoder's
    plus its decoder's), rather than an encoder x decoder grid that no terminal shows whole; a decoder whose
    size depends on the encoder shows its range, and a combination that fails to build is listed in red."""
    enc_counts: dict[str, set[int]] = {}
    dec_counts: dict[str, set[int]] = {}
    failed = []
    for enc, by_dec in parts.items():
        for dec, v in by_dec.items():
            if isinstance(v, str):
                failed.append((enc, dec, v))
                continue
            enc_counts.setdefault(enc, set()).add(v[0])
            dec_counts.setdefault(dec, set()).add(v[1])
    encoders = Table(title="encoder parameters")
    encoders.add_column("encoder")
    encoders.add_column("parameters", justify="right")
    for enc, values in enc_counts.items():
        encoders.add_row(enc, _count_cell(values))
    decoders = Table(
        title="decoder parameters",
        caption="trainable; a model has its encoder's plus its decoder's (`--json`: every pair's total)",
    )
    decoders.add_column("decoder")
    decoders.add_column("parameters", justify="right")
    decoders.add_column("samples (train / eval)", justify="right")
    for dec, values in dec_counts.items():
        sampled = samples.get(dec)
        decoders.add_row(
            dec, _count_cell(values), f"{sampled['train']} / {sampled['eval']}" if sampled else "–"
        )
    tables = [encoders, decoders]
    if failed:
        broken = Table(title="combinations that fail to build")
        for column in ("encoder", "decoder", "error"):
            broken.add_column(column, overflow="fold")
        for enc, dec, error in failed:
            broken.add_row(enc, dec, escape(error), style="red")
        tables.append(broken)
    return tables
