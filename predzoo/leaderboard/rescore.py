"""``predzoo leaderboard --rescore``: score every finished run of an output folder again from the
checkpoint it kept, without training.

A leaderboard keeps each run's ``best.pt`` beside its tables (``results/leaderboard/sync.sh`` copies it
with the light files), so a table can be re-scored with another predzoo's metrics, or its per-target
files rebuilt (scenes, new columns), in minutes rather than the hours its training took. Scoring is
seeded by the run's own seed, so the same code and data give back the same metrics: what the test of
this module holds it to.
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass, field
from pathlib import Path

from predzoo.checkpoints import BEST
from predzoo.errors import PredzooError
from predzoo.leaderboard.outputs import found_in, load_output
from predzoo.leaderboard.plan import Plan
from predzoo.leaderboard.runner import DONE, RunRecord, prepare_caches
from predzoo.leaderboard.worker import METRICS, read_json


@dataclass
class Rescored:
    """What a re-score did: the plan and records (with their new metrics) and the runs it could not."""

    plan: Plan
    records: list[RunRecord]
    shards: list[str]
    rescored: list[str] = field(default_factory=list)
    #: finished runs without a kept ``best.pt`` (their metrics are left as they were)
    without_checkpoint: list[str] = field(default_factory=list)
    #: runs whose scoring failed, with the error (the others are still re-scored and reported)
    failed: dict[str, str] = field(default_factory=dict)


def rescore(
    out: Path,
    *,
    device: str = "cpu",
    workers: int = 2,
    on_run: Callable[[RunRecord, int, int], None] | None = None,
    cache_progress: Callable[[str, int, int], None] | None = None,
) -> Rescored:
    """Score each finished run under ``out`` again from its ``best.pt`` on the plan's test split,
    rewriting its ``metrics.json`` and ``per_target.npz``; returns what was done (the caller writes the
    report). The plan's dataroot must be where the sweep read it.

    :param on_run: called with (record, index, total) before each run is scored.
    """
    from predzoo.pipeline import score_run

    out = Path(out)
    plan, records, shards = load_output(out)
    found_in(out, records)
    done = [r for r in records if r.state == DONE and r.run_dir]
    if not done:
        raise PredzooError(f"{out} holds no finished run to re-score")
    root = Path(plan.data.dataroot)
    if not root.exists():
        hint = (
            f"; simulate it again with `predzoo data synth --preset {plan.data.preset} --out {root}`"
            if plan.data.preset
            else ""
        )
        raise PredzooError(f"the sweep's dataroot {root} is not there{hint}")
    caches = prepare_caches(plan.data, workers=workers, progress=cache_progress)
    source = plan.data.source()
    result = Rescored(plan, records, shards)
    for i, rec in enumerate(done):
        run_dir = Path(rec.run_dir or "")
        if not (run_dir / BEST).is_file():
            result.without_checkpoint.append(rec.name)
            continue
        if on_run is not None:
            on_run(rec, i, len(done))
        try:
            score_run(run_dir, caches["test"], source, device=device)
        except (
            PredzooError,
            OSError,
            RuntimeError,
            ValueError,
        ) as exc:  # one bad checkpoint stops only itself
            result.failed[rec.name] = f"{type(exc).__name__}: {exc}"
            continue
        data = read_json(run_dir / METRICS) or {}
        rec.metrics, rec.constant_velocity = data.get("metrics"), data.get("constant_velocity")
        result.rescored.append(rec.name)
    return result
