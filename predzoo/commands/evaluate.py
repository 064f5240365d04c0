"""``predzoo evaluate``, ``predzoo submit`` and ``predzoo show``: use a trained run on a prepared cache."""

from __future__ import annotations

import argparse
import json
from collections.abc import Iterable, Iterator
from pathlib import Path
from typing import Any

from rich.console import Console

from predzoo.commands.checks import check_cache_dataset, check_dataroot_folder
from predzoo.commands.data import progress_bar
from predzoo.errors import PredzooError, SubmissionError

console = Console()
err_console = Console(stderr=True)
DATASET_HELP = (
    "the cache's dataset, nuscenes or a dataset plugin (av2); read from the cache's manifest, so the flag "
    "only checks it"
)


def add_parser(sub: argparse._SubParsersAction) -> None:
    ev = sub.add_parser(
        "evaluate", help="score a run's best checkpoint or a shipped model on a prepared cache"
    )
    add_model_flags(ev)
    ev.add_argument("--cache", type=Path, required=True, help="prepared cache of the split to score")
    ev.add_argument(
        "--dataroot",
        type=Path,
        default=None,
        help="for OffRoadRate and lanes_10 (the maps) and a dataset plugin's benchmark metrics",
    )
    ev.add_argument("--dataset", default=None, help=DATASET_HELP)
    ev.add_argument("--json", action="store_true", help="print the metrics as JSON")
    add_decoder_option_flag(ev)
    ev.set_defaults(func=evaluate_command)

    sm = sub.add_parser(
        "submit", help="write the challenge submission (global frame): nuScenes JSON, AV2 parquet"
    )
    add_model_flags(sm)
    sm.add_argument("--cache", type=Path, required=True)
    sm.add_argument("--dataset", default=None, help=DATASET_HELP)
    sm.add_argument(
        "--out",
        type=Path,
        required=True,
        help="submission file to write (.json for nuscenes, .parquet for av2)",
    )
    add_decoder_option_flag(sm)
    sm.set_defaults(func=submit_command)

    sh = sub.add_parser("show", help="render samples of a cache (and a run's predictions) as PNGs")
    sh.add_argument("--cache", type=Path, required=True)
    sh.add_argument("--index", type=int, nargs="+", default=[0], help="sample indices")
    add_model_flags(sh, required=False, what="draw its predictions too")
    sh.add_argument("--out", type=Path, default=Path("plots"), help="folder for the PNGs")
    add_decoder_option_flag(sh)
    sh.set_defaults(func=show_command)


def add_model_flags(p: argparse.ArgumentParser, required: bool = True, what: str = "") -> None:
    """``--run FOLDER`` or ``--model NAME``: a trained run or a shipped model (``predzoo models``)."""
    which = p.add_mutually_exclusive_group(required=required)
    tail = f"; {what}" if what else ""
    which.add_argument("--run", type=Path, default=None, help=f"a run folder (holds best.pt){tail}")
    which.add_argument(
        "--model", default=None, help=f"a shipped model by name (`predzoo models` lists them){tail}"
    )


def open_model(args: argparse.Namespace) -> tuple[Any, dict[str, Any]]:
    """The model ``--run`` or ``--model`` names, with the ``--decoder-option`` fields set, and its
    checkpoint."""
    options = decoder_options(args.decoder_option)
    if args.model is not None:
        from predzoo.zoo import load_shipped

        return load_shipped(args.model, decoder_options=options)
    from predzoo.checkpoints import load_model

    return load_model(args.run, decoder_options=options)


def add_decoder_option_flag(p: argparse.ArgumentParser) -> None:
    p.add_argument(
        "--decoder-option",
        action="append",
        default=[],
        metavar="NAME=VALUE",
        help="set a decoder config field for this evaluation (repeatable; VALUE is JSON, e.g. "
        "lane_filter_dist=2.0 or lane_filter_dist=null)",
    )


def decoder_options(pairs: list[str]) -> dict[str, object]:
    """``["lane_filter_dist=2.0", "ranking=ward"]`` → ``{"lane_filter_dist": 2.0, "ranking": "ward"}``:
    each value read as JSON, else kept as a string."""
    out: dict[str, object] = {}
    for pair in pairs:
        name, sep, value = pair.partition("=")
        if not sep or not name.strip():
            raise PredzooError(f"--decoder-option expects NAME=VALUE, got {pair!r}")
        try:
            out[name.strip()] = json.loads(value)
        except json.JSONDecodeError:
            out[name.strip()] = value
    return out


def _scored(args: argparse.Namespace) -> tuple[Any, Iterator[Any]]:
    from predzoo.data.dataset import CacheDataset, make_loader
    from predzoo.evaluation.evaluate import predictions

    model, ckpt = open_model(args)
    dataset = CacheDataset(args.cache)
    return dataset, predictions(model, make_loader(dataset, 32), seed=ckpt["run"]["seed"])


def evaluate_command(args: argparse.Namespace) -> int:
    """Score the run on the cache by the code path of ``predzoo run`` (predzoo's metrics, and with
    ``--dataroot`` the maps' and the dataset's own benchmark metrics); writes nothing into the run."""
    from predzoo.data.dataset import CacheDataset
    from predzoo.data.manifest import read_manifest
    from predzoo.evaluation.metrics import format_table, json_metrics, non_finite
    from predzoo.evaluation.scoring import score
    from predzoo.pipeline import DataSource, scoring_maps

    name = check_cache_dataset(args.dataset, args.cache)
    check_dataroot_folder(args.dataroot)
    model, ckpt = open_model(args)
    dataset = CacheDataset(args.cache)
    adapter, maps = None, None
    if args.dataroot is not None:
        version = str((read_manifest(Path(args.cache)) or {}).get("key", {}).get("version", ""))
        adapter, maps = scoring_maps(DataSource(args.dataroot, version, dataset=name), dataset.config)
    else:
        err_console.print(
            f"no --dataroot: predzoo's metrics only (the off-road rate and {name}'s own benchmark metrics"
            " come from its dataroot)",
            soft_wrap=True,
            highlight=False,
        )
    with progress_bar() as bar:
        task = bar.add_task("evaluate", total=len(dataset))
        metrics = score(
            model,
            dataset,
            ckpt["run"]["seed"],
            adapter=adapter,
            maps=maps,
            baseline=False,
            progress=lambda done, total: bar.update(task, completed=done),
        ).metrics
    broken = non_finite(metrics)
    if broken:
        err_console.print(
            f"not finite: {', '.join(broken)} (the model predicted non-finite coordinates; they count as"
            " infinitely far, misses and off-road)",
            soft_wrap=True,
            highlight=False,
        )
    if args.json:
        print(json.dumps(json_metrics(metrics), indent=1, allow_nan=False))
    else:
        from predzoo.commands.run import dataset_table_metrics

        columns = dataset_table_metrics(name)
        label = args.model if args.model is not None else str(args.run)
        console.print(format_table({label: metrics}, columns), soft_wrap=True, highlight=False)
    return 0


def _advancing(pairs: Iterable[Any], bar: Any, task: Any) -> Iterator[Any]:
    """``pairs`` of (batch, prediction), advancing the progress bar as each batch is consumed."""
    for batch, pred in pairs:
        yield batch, pred
        bar.advance(task, batch.size)


def submit_command(args: argparse.Namespace) -> int:
    """Write the cache's dataset's challenge submission; its format and ``--out``'s suffix are checked
    before the model is loaded."""
    from predzoo.registry import get_dataset_cls

    name = check_cache_dataset(args.dataset, args.cache)
    fmt = get_dataset_cls(name).submission_format()
    if args.out.suffix.lower() != fmt.suffix:
        got = f"'{args.out.suffix}'" if args.out.suffix else "no suffix"
        raise SubmissionError(
            f"--out {args.out}: dataset '{name}' submits {fmt.description}, a {fmt.suffix} file; got {got}"
        )
    dataset, preds = _scored(args)
    with progress_bar() as bar:
        task = bar.add_task("predict", total=len(dataset))
        count = fmt.write(args.out, _advancing(preds, bar, task), dataset.config)
    console.print(
        f"{count} predictions written to {args.out} ({fmt.description})", soft_wrap=True, highlight=False
    )
    return 0


def show_command(args: argparse.Namespace) -> int:
    from predzoo.data.batch import collate
    from predzoo.data.dataset import CacheDataset
    from predzoo.plots import plot_sample
    from predzoo.seeding import EVAL_EPOCH, step_generator

    dataset = CacheDataset(args.cache)
    bad = [i for i in args.index if not 0 <= i < len(dataset)]
    if bad:
        raise PredzooError(f"sample index {bad[0]} out of range: the cache holds {len(dataset)} samples")
    model = None
    if args.run is not None or args.model is not None:
        model, _ = open_model(args)
    args.out.mkdir(parents=True, exist_ok=True)
    for i in args.index:
        batch = collate([dataset[i]])
        pred = model.predict(batch, generator=step_generator(0, EVAL_EPOCH, i)) if model is not None else None
        path = plot_sample(
            (batch, 0), pred, args.out / f"sample-{i}.png", title=f"sample {i}: {batch.tokens[0][:16]}…"
        )
        console.print(f"wrote {path}")
    return 0
