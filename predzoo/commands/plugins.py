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


def parameter_counts(registry: str | None = None) -> dict[str, dict[str, int | str]]:
    """``{encoder preset: {decoder preset: trainable parameters}}``; a failing build gives its error."""
    from predzoo.errors import PredzooError
    from predzoo.registry import build_predictor, load_presets

    presets = load_presets(registry)
    counts: dict[str, dict[str, int | str]] = {}
    for enc in presets.encoders:
        counts[enc] = {}
        for dec in presets.decoders:
            try:
                counts[enc][dec] = build_predictor(enc, dec, registry=presets).num_parameters()
            except (PredzooError, ValueError, TypeError) as exc:
                counts[enc][dec] = f"error: {exc}"
    return counts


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
    params = parameter_counts(args.registry) if args.params else None
    samples = preset_sample_counts(args.registry) if args.params else None
    if args.json:
        extra = {"parameters": params, "samples": samples} if params else {}
        print(json.dumps({"components": rows, **extra}, indent=2))
        return 0
    console = Console()
    table = Table(title="predzoo plugins")
    for column in ("Name", "Kind", "Distribution", "Version", "Module"):
        table.add_column(column)
    for r in rows:
        kind = r["kind"].replace("_", " ")
        where = (r["distribution"] or "", r["version"] or "")
        if r["status"] == "ok":
            table.add_row(r["name"], kind, *where, r["module"])
        else:
            kind = kind if r["status"] == "failed" else f"{kind} (clash)"
            table.add_row(r["name"], kind, *where, escape(r["error"] or ""), style="red")
    console.print(table)
    if params:
        decoders = list(next(iter(params.values())))
        ptable = Table(title="trainable parameters (encoder preset x decoder preset)")
        ptable.add_column("encoder")
        for dec in decoders:
            ptable.add_column(dec, justify="right")
        for enc, by_dec in params.items():
            cells = [f"{v:,}" if isinstance(v, int) else f"[red]{v}[/]" for v in by_dec.values()]
            ptable.add_row(enc, *cells)
        if samples:
            ptable.add_section()
            ptable.add_row(
                "samples (train / eval)",
                *[f"{samples[d]['train']} / {samples[d]['eval']}" if d in samples else "–" for d in decoders],
            )
        console.print(ptable)
    return 0
