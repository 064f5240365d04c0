"""Did each leaderboard run converge? Its validation curve from ``log.jsonl``, and the wall time of a sweep.

A table is only as good as the training behind it (issue 11): a row whose model was still improving
when training stopped, or whose selected epoch is one lucky dip of a noisy curve, says little about its
architecture. For every finished run this reads the per-epoch validation metric the trainer selects on
(``SELECT_METRIC`` on the model-selection split) and reports

- the selected (best) epoch and its value;
- the *gain in the last fifth*: how much the best value improved over the last fifth of the epochs,
  relative to the final best, ``(best up to 80 % of the epochs − best overall) / best overall``. Below
  1 % the curve has flattened (the ``standard`` budget was chosen so that every decoder's is).

The sweep's wall time is the union of the runs' worker intervals (``status.json``), so time between
sittings of a resumed sweep does not count and parallel runs are not counted twice; the worker time of
attempts that were interrupted and resumed is reported beside it.
"""

from __future__ import annotations

import json
import math
from collections.abc import Sequence
from dataclasses import dataclass
from pathlib import Path

from predzoo.training.trainer import SELECT_METRIC

#: the share of the epochs, at the end, over which the gain is measured
LAST_SHARE = 0.2
#: a run whose best improved by less than this in the last fifth has flattened
FLAT = 0.01
LOG = "log.jsonl"
STATUS = "status.json"


@dataclass(frozen=True)
class Convergence:
    """One run's validation curve and what it says."""

    #: ``val_<SELECT_METRIC>`` per epoch (NaN where an epoch logged none).
    curve: tuple[float, ...]
    #: epoch index where fine-tuning starts (``None`` without a pre-training stage).
    finetune_start: int | None
    best_epoch: int
    best: float
    #: relative improvement of the best value over the last fifth of the epochs.
    last_fifth_gain: float

    @property
    def flat(self) -> bool:
        return self.last_fifth_gain < FLAT


def read_convergence(run_dir: str | Path, metric: str = f"val_{SELECT_METRIC}") -> Convergence | None:
    """The run's :class:`Convergence`, or ``None`` when it has no usable ``log.jsonl``."""
    try:
        lines = (Path(run_dir) / LOG).read_text().splitlines()
        history = [json.loads(line) for line in lines if line.strip()]
    except (OSError, ValueError):
        return None
    history = [h for h in history if isinstance(h, dict) and "epoch" in h]
    if not history:
        return None
    curve = tuple(float(h.get(metric, math.nan)) for h in history)
    finite = [(v, i) for i, v in enumerate(curve) if math.isfinite(v)]
    if not finite:
        return None
    best, best_epoch = min(finite)
    cut = max(1, math.ceil(len(curve) * (1 - LAST_SHARE)))
    early = [v for v, i in finite if i < cut]
    gain = (min(early) - best) / best if early and best > 0 else math.nan
    start = next((i for i, h in enumerate(history) if h.get("stage") == "finetune"), None)
    return Convergence(curve, start if start else None, best_epoch, best, gain)


@dataclass(frozen=True)
class SweepTime:
    """How long a sweep took on the clock."""

    #: seconds during which at least one run's last attempt was in its worker.
    wall_s: float
    #: worker seconds of earlier, interrupted attempts (resumed runs), which ``wall_s`` does not cover.
    earlier_attempts_s: float


def sweep_time(run_dirs: Sequence[str | Path]) -> SweepTime | None:
    """The sweep's :class:`SweepTime` from the runs' ``status.json`` (``started`` and ``finished`` of the
    last attempt, ``wall_s`` over all attempts); ``None`` when no run has finished."""
    spans, earlier = [], 0.0
    for d in run_dirs:
        try:
            status = json.loads((Path(d) / STATUS).read_text())
        except (OSError, ValueError):
            continue
        start, end, worker = status.get("started"), status.get("finished"), status.get("wall_s")
        if not (isinstance(start, int | float) and isinstance(end, int | float) and end >= start):
            continue
        spans.append((float(start), float(end)))
        if isinstance(worker, int | float):
            earlier += max(0.0, float(worker) - (end - start))
    if not spans:
        return None
    spans.sort()
    total, (lo, hi) = 0.0, spans[0]
    for a, b in spans[1:]:
        if a > hi:
            total, lo, hi = total + hi - lo, a, b
        else:
            hi = max(hi, b)
    return SweepTime(total + hi - lo, earlier)
