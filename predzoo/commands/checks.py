"""Every name a command takes, checked before any work starts.

A misspelt encoder must not cost a SUMO-town simulation and three caches first, nor leave an empty run
folder behind: each command calls these checks right after parsing, and each failure is one line that
lists the known names and, when one is close, suggests it.
"""

from __future__ import annotations

import argparse
from collections.abc import Iterable
from pathlib import Path

from predzoo.errors import CacheError, PredzooError, did_you_mean


def check_choice(what: str, value: str, known: Iterable[str]) -> str:
    """``value`` if it is one of ``known``; else a :class:`PredzooError` naming them all."""
    names = sorted(known)
    if value not in names:
        raise PredzooError(
            f"unknown {what} '{value}' (known: {', '.join(names) or 'none'}){did_you_mean(value, names)}"
        )
    return value


def check_budget(name: str) -> str:
    from predzoo.training.budgets import BUDGETS

    return check_choice("budget", name, BUDGETS)


def check_sumo_preset(name: str) -> str:
    from predzoo.synth.sumo_town.presets import PRESETS

    return check_choice("SUMO-town preset", name, PRESETS)


def check_dataset(name: str) -> str:
    """A registered dataset plugin (``nuscenes``, SUMO-town's format too; ``av2``; a third party's)."""
    from predzoo.registry import list_datasets

    return check_choice("dataset", name, list_datasets())


def check_dataroot_folder(dataroot: Path | None) -> None:
    """``--dataroot``, when given, is a folder (without it, SUMO-town is simulated in the dataset's format)."""
    if dataroot is not None and not dataroot.is_dir():
        what = "is not a folder" if dataroot.exists() else "does not exist"
        raise PredzooError(f"--dataroot {dataroot} {what}")


def check_cache_dataset(flag: str | None, cache: Path) -> str:
    """The dataset ``cache`` was prepared from (its manifest says); ``--dataset``, when given, only checks
    it, so a nuScenes command never scores an AV2 cache by the nuScenes rules or the other way round."""
    from predzoo.data.manifest import cache_dataset

    if flag is not None:
        check_dataset(flag)
    actual = cache_dataset(cache)
    if flag is not None and flag != actual:
        raise CacheError(
            f"--dataset {flag}: cache {cache} was prepared from dataset '{actual}' "
            f"(pass --dataset {actual}, or leave it out)"
        )
    return actual


def check_split(dataset: str, split: str) -> str:
    """A split the dataset's adapter knows (its ``splits``: the prediction-challenge splits for nuScenes)."""
    from predzoo.registry import get_dataset_cls

    return check_choice(f"{dataset} split", split, get_dataset_cls(dataset).splits)


def check_model(encoder: str, decoder: str, registry: str | None = None) -> None:
    """The encoder preset and the decoder (a preset of ``registry.toml`` or a decoder plugin) exist."""
    from predzoo.registry import list_decoders, load_presets

    presets = load_presets(registry)
    check_choice("encoder preset", encoder, presets.encoders)
    if decoder not in presets.decoders and decoder not in list_decoders():
        check_choice("decoder (preset or plugin)", decoder, {*presets.decoders, *list_decoders()})


def check_device(name: str) -> str:
    """A torch device string that this machine can use (``cpu``, ``cuda``, ``cuda:1``, ``mps``)."""
    import torch

    try:
        device = torch.device(name)
    except (RuntimeError, ValueError):
        raise PredzooError(
            f"unknown device '{name}' (use cpu, cuda, cuda:N or mps){did_you_mean(name, ['cpu', 'cuda', 'mps'])}"
        ) from None
    if device.type == "cuda":
        if not torch.cuda.is_available():
            raise PredzooError(f"device '{name}': CUDA is not available to this torch ({torch.__version__})")
        if device.index is not None and device.index >= torch.cuda.device_count():
            raise PredzooError(f"device '{name}': only {torch.cuda.device_count()} CUDA device(s) here")
    elif device.type == "mps" and not torch.backends.mps.is_available():
        raise PredzooError(f"device '{name}': MPS is not available on this machine")
    elif device.type not in ("cpu", "cuda", "mps"):
        raise PredzooError(f"device '{name}': predzoo runs on cpu, cuda or mps, not {device.type}")
    return name


def check_at_least(flag: str, value: int | None, least: int = 1) -> None:
    if value is not None and value < least:
        raise PredzooError(f"{flag} must be at least {least}, got {value}")


def check_training_args(args: argparse.Namespace) -> None:
    """The names and counts of ``run``, ``train`` and ``leaderboard``, before anything is written."""
    check_budget(args.budget)
    check_device(args.device)
    if hasattr(args, "dataset"):
        check_dataset(args.dataset)
    if getattr(args, "dataroot", None) is None and hasattr(args, "preset"):
        check_sumo_preset(args.preset)
    for flag in ("seeds", "jobs", "batch_size", "num_samples", "train_samples", "eval_samples"):
        check_at_least(f"--{flag.replace('_', '-')}", getattr(args, flag, None))
    # 0: a stage skipped, no early stop, no step decay
    for flag in ("pretrain_epochs", "finetune_epochs", "patience", "lr_step_epochs"):
        check_at_least(f"--{flag.replace('_', '-')}", getattr(args, flag, None), least=0)
    recipe = getattr(args, "recipe", None)
    if recipe is not None:
        from predzoo.run_config import RECIPES

        check_choice("recipe", recipe, RECIPES)
    optimizer = getattr(args, "optimizer", None)
    if optimizer is not None:
        from predzoo.run_config import OPTIMIZERS

        check_choice("optimizer", optimizer, OPTIMIZERS)
    schedule = getattr(args, "lr_schedule", None)
    if schedule is not None:
        from predzoo.run_config import LR_SCHEDULES

        check_choice("lr schedule", schedule, LR_SCHEDULES)


#: ``predzoo leaderboard --executor`` choices
EXECUTORS = ("process", "ray")


def check_leaderboard_args(args: argparse.Namespace) -> None:
    """The executor, its Ray cluster and the shard of ``leaderboard``, before any simulation or training.

    An unreachable ``--ray-address`` is found by opening a TCP connection (3 s), not by ``ray.init``,
    which retries for minutes; ``--shard auto`` outside a SLURM array job names the variables it needs.
    """
    from predzoo.leaderboard.plan import parse_shard

    check_choice("executor", args.executor, EXECUTORS)
    check_at_least("--cpus-per-run", args.cpus_per_run)
    if args.gpus_per_run < 0:
        raise PredzooError(f"--gpus-per-run must be at least 0, got {args.gpus_per_run}")
    if args.executor == "ray":
        from predzoo.leaderboard.ray_executor import check_reachable, import_ray

        import_ray()
        if args.ray_address:
            check_reachable(args.ray_address)
    elif args.ray_address or args.gpus_per_run:
        flag = "--ray-address" if args.ray_address else "--gpus-per-run"
        raise PredzooError(f"{flag} needs --executor ray (the process pool uses --device)")
    parse_shard(args.shard)
