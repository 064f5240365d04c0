"""Did each leaderboard run converge? Its validation curve from ``log.jsonl``, and the wall time of a sweep.

A table is only as good as the training behind it: a row whose model was still improving
when training stopped, or whose selected epoch is one lucky dip of a noisy curve, says little about its
architecture. For every finished run this reads the per-epoch validation metric the trainer selects on
(``SELECT_METRIC`` on the model-selection split) and reports

- the selected (best) epoch and its value;
- the *gain in the last fifth*: how much the best value improved over the last fifth of the epochs
  (at least one), relative to the final best, ``(best before the last fifth − best overall) / best
  overall``. Below 1 % the curve has flattened (the ``standard`` budget was chosen from such
  curves; its report lists every run's gain). A run of a single epoch has no gain to measure (NaN).

The sweep's wall time is the union of the runs' worker intervals (every attempt's, as ``status.json``
keeps them), so time between sittings of a resumed sweep does not count and parallel runs are not
counted twice.
"""

from __future__ import annotations

import json
import math
from collections.abc import Sequence
from dataclasses import dataclass
from pathlib import Path

from predzoo.leaderboard.worker import STATUS
from predzoo.training.trainer import HISTORY, SELECT_METRIC

#: the share of the epochs, at the end, over which the gain is measured
LAST_SHARE = 0.2
#: a run whose best improved by less than this in the last fifth has flattened
FLAT = 0.01


@dataclass(frozen=True)
class Convergence:
    """One run's validation curve and what it says (epochs counted from 0, as ``log.jsonl`` does)."""

    #: ``val_<SELECT_METRIC>`` per epoch (NaN where an epoch logged none).
    curve: tuple[float, ...]
    #: epoch where fine-tuning starts (``None`` without a pre-training stage).
    finetune_start: int | None
    best_epoch: int
    best: float
    #: relative improvement of the best value over the last fifth of the epochs (NaN: too few epochs).
    last_fifth_gain: float

    @property
    def flat(self) -> bool:
        return self.last_fifth_gain < FLAT


def read_convergence(run_dir: str | Path, metric: str = f"val_{SELECT_METRIC}") -> Convergence | None:
    """The run's :class:`Convergence`, or ``None`` when it has no usable ``log.jsonl``.

    Records are placed by their ``epoch`` (the last record of an epoch wins: a resumed run may log one
    twice, or skip one if it was killed between its checkpoint and its log line).
    """
    try:
        lines = (Path(run_dir) / HISTORY).read_text().splitlines()
        records = [json.loads(line) for line in lines if line.strip()]
        by_epoch = {int(h["epoch"]): h for h in records if isinstance(h, dict) and "epoch" in h}
        values = {e: float(h.get(metric, math.nan)) for e, h in by_epoch.items()}
    except (OSError, ValueError, TypeError):
        return None
    if not values:
        return None
    epochs = max(values) + 1
    curve = tuple(values.get(e, math.nan) for e in range(epochs))
    finite = [(v, e) for e, v in enumerate(curve) if math.isfinite(v)]
    if not finite:
        return None
    best, best_epoch = min(finite)
    cut = epochs - max(1, round(epochs * LAST_SHARE))  # the last fifth: epochs cut … end
    early = [v for v, e in finite if e < cut]
    gain = (min(early) - best) / best if early and best > 0 else math.nan
    start = min((e for e, h in by_epoch.items() if h.get("stage") == "finetune"), default=None)
    return Convergence(curve, start if start else None, best_epoch, best, gain)


def relative_spread(values: Sequence[float]) -> float | None:
    """``(max − min) / mean`` of the seeds' best values: how far apart seeds land, the yardstick for a
    curve's remaining gain (``None`` for fewer than two values or a non-positive mean)."""
    if len(values) < 2:
        return None
    mean = sum(values) / len(values)
    return (max(values) - min(values)) / mean if mean > 0 else None


@dataclass(frozen=True)
class SweepTime:
    """How long a sweep took on the clock."""

    #: seconds during which at least one run was in its worker, over every sitting.
    wall_s: float
    #: runs whose time is known (every attempt's span, or the start and end of a single attempt).
    runs: int


def attempt_spans(status: dict) -> list[tuple[float, float]]:
    """``(start, end)`` of each attempt of a run from its ``status.json``: the ``spans`` the worker keeps,
    else (older runs) the start and end of its last attempt."""
    spans = status.get("spans")
    if isinstance(spans, list) and spans:
        return [(float(a), float(b)) for a, b in spans if b >= a]
    start, end = status.get("started"), status.get("finished")
    if isinstance(start, int | float) and isinstance(end, int | float) and end >= start:
        return [(float(start), float(end))]
    return []


def sweep_time(run_dirs: Sequence[str | Path]) -> SweepTime | None:
    """The sweep's :class:`SweepTime`: the union of its runs' attempt spans (``None`` when none has one)."""
    spans, runs = [], 0
    for d in run_dirs:
        try:
            status = json.loads((Path(d) / STATUS).read_text())
            mine = attempt_spans(status)
        except (OSError, ValueError, TypeError):
            continue
        spans += mine
        runs += bool(mine)
    if not spans:
        return None
    spans.sort()
    total, (lo, hi) = 0.0, spans[0]
    for a, b in spans[1:]:
        if a > hi:
            total, lo, hi = total + hi - lo, a, b
        else:
            hi = max(hi, b)
    return SweepTime(total + hi - lo, runs)
