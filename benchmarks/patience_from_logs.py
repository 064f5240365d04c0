"""What early stopping (``--patience P``) would have done to a finished leaderboard sweep.

Replays each run's ``log.jsonl`` (validation minADE_10 and seconds per epoch) through the trainer's own
rule, :meth:`predzoo.run_config.RunConfig.patience_exhausted`, and reports, per patience, the share
of training and validation time it would have saved and how much worse the selected checkpoint's
validation minADE_10 would have been than the one the full budget selected. No training is run::

    python benchmarks/patience_from_logs.py /work/lb-standard2 --patience 5 8 10
"""

from __future__ import annotations

import argparse
import json
import statistics
from collections import defaultdict
from pathlib import Path

from predzoo.leaderboard.worker import read_json
from predzoo.run_config import RunConfig


def replay(log: list[dict], run: RunConfig) -> tuple[int, float]:
    """(epochs trained, best validation minADE_10 at that point) under ``run.patience``."""
    best, best_epoch = float("inf"), -1
    for epoch, record in enumerate(log):
        if run.patience_exhausted(epoch - 1, best_epoch):
            return epoch, best
        if record["val_minADE_10"] < best:
            best, best_epoch = record["val_minADE_10"], epoch
    return len(log), best


def main(argv: list[str] | None = None) -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("sweep", type=Path, help="a leaderboard output folder (with runs/)")
    parser.add_argument("--patience", type=int, nargs="+", default=[5, 8, 10])
    args = parser.parse_args(argv)
    runs = []
    for run_dir in sorted((args.sweep / "runs").iterdir()):
        spec, log_path = read_json(run_dir / "spec.json"), run_dir / "log.jsonl"
        if spec is None or not log_path.is_file() or read_json(run_dir / "metrics.json") is None:
            continue  # not finished
        log = [json.loads(line) for line in log_path.read_text().splitlines() if line.strip()]
        runs.append((run_dir.name.rsplit("-", 1)[0], RunConfig.from_dict(spec["run"]), log))
    print(f"{len(runs)} finished runs in {args.sweep}")
    for patience in args.patience:
        saved = total = 0.0
        worse: list[float] = []
        stops: dict[str, list[int]] = defaultdict(list)
        for name, run, log in runs:
            run = RunConfig.from_dict({**run.to_dict(), "patience": patience})
            epochs, best = replay(log, run)
            seconds = [r["train_seconds"] + r["val_seconds"] for r in log]
            total += sum(seconds)
            saved += sum(seconds[epochs:])
            full = min(r["val_minADE_10"] for r in log)
            worse.append((best - full) / full)
            stops[name.rsplit("-seed", 1)[0]].append(epochs)
        print(
            f"patience {patience}: saves {saved / total:.0%} of the time; the selected validation "
            f"minADE_10 is worse by {statistics.mean(worse):.2%} on average, {max(worse):.2%} at most"
        )
        for combo, epochs in stops.items():
            print(f"    {combo}: stops after {', '.join(map(str, epochs))} epochs")


if __name__ == "__main__":
    main()
