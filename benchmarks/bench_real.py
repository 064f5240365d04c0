"""Model cost on real-sized lane graphs: the first 32 targets of a prepared cache.

The synthetic graphs of ``bench_model.py`` have 8 or 32 nodes; SUMO-town and nuScenes scenes have up to
~90 in the extent, and route attention, traversal sampling and K-means all grow with that. This file
builds its batch from a real cache instead and reports, per component, where a step's time goes.

Run as a script (a table per stage; ``--json`` for machine-readable output)::

    python benchmarks/bench_real.py --cache /tmp/spd/cache-val --samples 200 1000 --rounds 7

or as pytest-benchmark tests (cache from ``PREDZOO_BENCH_CACHE``, else the fixture's)::

    PREDZOO_BENCH_CACHE=<cache> python -m pytest benchmarks/bench_real.py --benchmark-enable -q

``--checkpoint`` (``PREDZOO_BENCH_CHECKPOINT`` under pytest) times a trained gat2 + pgp checkpoint instead
of a fresh model: its policy concentrates the roll-outs on few traversals, as in most of fine-tuning.

Components are timed by wrapping the decoder's pieces (encoder, policy, traversal sampling, route
context, trajectory MLP, K-means, loss) with wall-clock timers, so the script measures any checkout
whose model has those pieces: point ``PYTHONPATH`` at another checkout's packages to time it side by
side. Backward and the Adam step are timed as wholes.
"""

from __future__ import annotations

import argparse
import contextlib
import functools
import json
import os
import statistics
import sys
import time
from collections import defaultdict
from collections.abc import Iterator
from contextlib import contextmanager
from pathlib import Path
from typing import Any

import torch

BATCH = 32
COMPONENTS = ("encoder", "policy", "sampling", "route", "trajectory", "kmeans", "loss")


def load_batch(cache: str | Path, size: int = BATCH) -> Any:
    """The first ``size`` targets of ``cache`` as one collated batch."""
    from predzoo.data.batch import collate
    from predzoo.data.dataset import CacheDataset

    data = CacheDataset(cache)
    return collate([data[i] for i in range(min(size, len(data)))])


class Timers:
    """Accumulates wall time per name; ``wrap`` replaces an attribute with a timed version of itself."""

    def __init__(self) -> None:
        self.total: dict[str, float] = defaultdict(float)
        self._undo: list[tuple[Any, str, Any]] = []
        self._depth = 0

    def wrap(self, owner: Any, attr: str, name: str) -> None:
        if not hasattr(owner, attr):
            return
        fn = getattr(owner, attr)

        def timed(*args: Any, **kwargs: Any) -> Any:
            t0 = time.perf_counter()
            try:
                return fn(*args, **kwargs)
            finally:
                self.total[name] += time.perf_counter() - t0

        self._undo.append(
            (owner, attr, owner.__dict__.get(attr, _MISSING) if hasattr(owner, "__dict__") else _MISSING)
        )
        setattr(owner, attr, timed)

    def restore(self) -> None:
        for owner, attr, old in reversed(self._undo):
            if old is _MISSING:
                delattr(owner, attr)
            else:
                setattr(owner, attr, old)
        self._undo.clear()

    @contextmanager
    def section(self, name: str) -> Iterator[None]:
        t0 = time.perf_counter()
        yield
        self.total[name] += time.perf_counter() - t0


_MISSING = object()


def instrument(model: Any, timers: Timers) -> None:
    """Wrap the model's components (whatever of them this checkout has) with ``timers``."""
    import predzoo.model.sampling_decoder as decoding

    dec = model.decoder
    plugin = sys.modules[type(dec).__module__]
    timers.wrap(model.encoder, "forward", "encoder")
    if hasattr(dec, "policy"):
        timers.wrap(dec.policy, "forward", "policy")
    timers.wrap(plugin, "sample_traversals", "sampling")
    timers.wrap(dec, "route_context", "route")
    if hasattr(dec, "trajectory"):
        if hasattr(dec.trajectory, "sampled"):  # the whole MLP in one call (this checkout on)
            timers.wrap(dec.trajectory, "sampled", "trajectory")
        else:  # older checkouts: the first layer, then the rest
            timers.wrap(dec.trajectory, "tail_from", "trajectory")
            timers.wrap(dec.trajectory.head, "sampled", "trajectory")
    timers.wrap(decoding, "batched_kmeans", "kmeans")
    timers.wrap(dec, "loss", "loss")


def _sync(device: torch.device) -> None:
    if device.type == "cuda":
        torch.cuda.synchronize()


def measure(
    batch: Any,
    *,
    samples: int,
    stage: str,
    rounds: int = 7,
    warmup: int = 2,
    device: str = "cpu",
    seed: int = 0,
    checkpoint: str | Path | None = None,
) -> dict[str, float]:
    """Median milliseconds per component of one training step (``stage`` = ``pretrain``/``finetune``),
    of inference (``stage`` = ``inference``; adds ``per_sample``), or of the encoder's forward and
    backward alone (``stage`` = ``encoder``, on the mean square of its outputs; no Adam step): the floor
    under every step, whatever the decoder.

    Without ``checkpoint`` the model is fresh, whose policy spreads its roll-outs over ~650 distinct
    traversals per target at S = 1000 (the issue's worst case); a trained gat2 + pgp checkpoint's policy
    concentrates them on ~40, which is what most of a fine-tuning run sees.

    Under torch's deterministic CPU kernels, as ``predzoo.training.trainer.train`` runs (about 5 % faster
    than the default kernels on this batch: the serial ``index_put`` backward beats the atomic one).
    """
    try:
        from predzoo.seeding import deterministic_kernels
    except ImportError as exc:  # an older checkout, whose trainer ran the default kernels
        if exc.name != "predzoo.seeding":
            raise
        _note("this checkout has no deterministic kernels: timed with the default ones, as its trainer ran")

        def deterministic_kernels(device: str) -> contextlib.AbstractContextManager[None]:
            return contextlib.nullcontext()

    with deterministic_kernels(device):
        return _measure(
            batch,
            samples=samples,
            stage=stage,
            rounds=rounds,
            warmup=warmup,
            device=device,
            seed=seed,
            checkpoint=checkpoint,
        )


def _measure(
    batch: Any,
    *,
    samples: int,
    stage: str,
    rounds: int,
    warmup: int,
    device: str,
    seed: int,
    checkpoint: str | Path | None,
) -> dict[str, float]:
    dev = torch.device(device)
    torch.manual_seed(seed)
    model = _gat2_pgp(samples)
    if checkpoint is not None:
        model.load_state_dict(torch.load(checkpoint, map_location="cpu", weights_only=True)["model"])
    model = model.to(dev)
    batch = batch.to(dev)
    opt = torch.optim.Adam(model.parameters(), lr=1e-4)
    runs: dict[str, list[float]] = defaultdict(list)
    for r in range(warmup + rounds):
        timers = Timers()
        instrument(model, timers)
        gen = torch.Generator().manual_seed(seed + r)
        _sync(dev)
        t0 = time.perf_counter()
        if stage == "inference":
            with timers.section("forward"):
                model.predict(batch, generator=gen)
                _sync(dev)
        elif stage == "encoder":  # the encoder alone: the part of every step that no decoder choice changes
            model.train()
            with timers.section("forward"):
                out = model.encoder(batch)
                loss = out.nodes.square().mean() + out.motion.square().mean()
                _sync(dev)
            with timers.section("backward"):
                opt.zero_grad(set_to_none=True)
                loss.backward()
                _sync(dev)
        else:
            model.train().set_stage(stage)
            with timers.section("forward"):
                pred = model(batch, generator=gen)
                loss = model.loss(batch, pred)["total"]
                _sync(dev)
            with timers.section("backward"):
                opt.zero_grad(set_to_none=True)
                loss.backward()
                _sync(dev)
            with timers.section("adam"):
                opt.step()
                _sync(dev)
        timers.total["step"] = time.perf_counter() - t0
        timers.restore()
        if r >= warmup:
            for name, value in timers.total.items():
                runs[name].append(value * 1000)
    out = {name: statistics.median(values) for name, values in runs.items()}
    if stage == "inference":
        out["per_sample"] = out["step"] / batch.size
    if dev.type == "cuda":
        out["peak_mb"] = torch.cuda.max_memory_allocated(dev) / 2**20
    return out


@functools.cache
def _note(message: str) -> None:
    """Say once on stderr how an older checkout is being timed."""
    print(f"bench_real: {message}", file=sys.stderr)


def _gat2_pgp(samples: int) -> Any:
    """A fresh gat2 + pgp model drawing ``samples`` trajectories, in this checkout's API or in that of
    older checkouts (``Predictor.from_presets``, one ``num_samples``), so that the
    issue's baseline (main@06b2669) can be timed by this script."""
    try:
        from predzoo.registry import build_predictor
    except ImportError as exc:
        if exc.name != "predzoo.registry":
            raise
        _note("this checkout has no build_predictor: built by Predictor.from_presets, one num_samples")
        from predzoo.model.predictor import Predictor

        return Predictor.from_presets("gat2", "pgp", num_samples=samples)
    return build_predictor("gat2", "pgp", train_samples=samples, eval_samples=samples)


def _table(results: dict[str, dict[str, float]]) -> str:
    names = ["step", "forward", *COMPONENTS, "backward", "adam", "per_sample"]
    cols = list(results)
    lines = ["| ms (median) | " + " | ".join(cols) + " |", "|---|" + "---:|" * len(cols)]
    for name in names:
        if any(name in r for r in results.values()):
            cells = [f"{results[c][name]:.1f}" if name in results[c] else "–" for c in cols]
            lines.append(f"| {name} | " + " | ".join(cells) + " |")
    return "\n".join(lines)


@contextlib.contextmanager
def _route_attention(side: str) -> Iterator[None]:
    """Swap ``AttentionPool.along_paths`` for the straightforward reference while ``side`` is that."""
    from predzoo.model.layers import AttentionPool
    from predzoo.testing import reference_along_paths

    fast = AttentionPool.along_paths
    if side == "reference":
        AttentionPool.along_paths = lambda pool, *args: reference_along_paths(pool, *args)  # type: ignore[method-assign]
    try:
        yield
    finally:
        AttentionPool.along_paths = fast  # type: ignore[method-assign]


def main(argv: list[str] | None = None) -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--cache", default=os.environ.get("PREDZOO_BENCH_CACHE"), required=False)
    parser.add_argument("--samples", type=int, nargs="+", default=[200, 1000])
    parser.add_argument(
        "--stages",
        nargs="+",
        choices=["finetune", "pretrain", "inference", "encoder"],
        default=["finetune", "pretrain", "inference", "encoder"],
    )
    parser.add_argument("--rounds", type=int, default=7)
    parser.add_argument("--threads", type=int, default=2)
    parser.add_argument("--device", default="cpu")
    parser.add_argument(
        "--checkpoint",
        help="a trained gat2 + pgp checkpoint (best.pt / last.pt) to time instead of a fresh model",
    )
    parser.add_argument("--json", action="store_true")
    parser.add_argument(
        "--compare-reference",
        action="store_true",
        help="also time each case with the straightforward route attention "
        "(predzoo.testing.reference_along_paths), interleaved round by round in this process",
    )
    args = parser.parse_args(argv)
    if not args.cache:
        parser.error("--cache (or PREDZOO_BENCH_CACHE) is required")
    torch.set_num_threads(args.threads)
    batch = load_batch(args.cache)
    results = {}
    for stage in args.stages:
        for s in args.samples if stage not in ("pretrain", "encoder") else args.samples[:1]:
            if not args.compare_reference:
                results[f"{stage} S={s}"] = measure(
                    batch,
                    samples=s,
                    stage=stage,
                    rounds=args.rounds,
                    device=args.device,
                    checkpoint=args.checkpoint,
                )
                continue
            runs: dict[str, list[dict[str, float]]] = {"fast": [], "reference": []}
            for r in range(args.rounds):  # interleaved, so both sides see the same machine load
                for side in ("fast", "reference") if r % 2 == 0 else ("reference", "fast"):
                    with _route_attention(side):
                        runs[side].append(
                            measure(
                                batch,
                                samples=s,
                                stage=stage,
                                rounds=1,
                                warmup=int(r == 0),
                                device=args.device,
                                checkpoint=args.checkpoint,
                            )
                        )
            for side, rows in runs.items():
                results[f"{stage} S={s} {side}"] = {k: statistics.median(r[k] for r in rows) for k in rows[0]}
    if args.json:
        print(json.dumps({"nodes": batch.max_nodes, "batch": batch.size, "results": results}))
    else:
        print(f"batch {batch.size}, {batch.max_nodes} padded nodes, {torch.get_num_threads()} threads")
        print(_table(results))


# --- pytest-benchmark entry points -----------------------------------------------------------------


def _case(stage: str, samples: int) -> Any:
    import pytest

    return pytest.param(stage, samples, id=f"{stage}-S{samples}")


CASES = [_case(st, s) for st in ("finetune", "inference") for s in (200, 1000)] + [
    _case("pretrain", 200),
    _case("encoder", 200),
]


def _parametrize() -> Any:
    import pytest

    return pytest.mark.parametrize(("stage", "samples"), CASES)


@_parametrize()
def test_real_batch(benchmark: Any, bench_cache: Path, stage: str, samples: int) -> None:
    """One step (forward, backward, Adam; or inference) on the first 32 targets; components in extra_info."""
    batch = load_batch(bench_cache)
    result: dict[str, float] = {}
    checkpoint = os.environ.get("PREDZOO_BENCH_CHECKPOINT") or None
    benchmark.pedantic(
        lambda: result.update(
            measure(batch, samples=samples, stage=stage, rounds=1, warmup=0, checkpoint=checkpoint)
        ),
        rounds=5,
        warmup_rounds=1,
    )
    assert result["step"] > 0 and ("per_sample" in result) == (stage == "inference")
    benchmark.extra_info.update(result, nodes=batch.max_nodes, threads=torch.get_num_threads())


if __name__ == "__main__":
    main()
