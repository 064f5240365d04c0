"""Read a leaderboard output folder back (its ``runs.json`` and run folders), and join the outputs of
one leaderboard's shards (``predzoo leaderboard --merge``)."""

from __future__ import annotations

import json
from collections.abc import Sequence
from pathlib import Path

from predzoo.errors import PredzooError
from predzoo.leaderboard.plan import Plan
from predzoo.leaderboard.runner import RUNS_JSON, STATES, RunRecord
from predzoo.leaderboard.worker import STATUS, read_json

#: when shards disagree about a run, the most advanced state wins
_RANK = {state: i for i, state in enumerate(STATES)}


def load_output(path: Path) -> tuple[Plan, list[RunRecord], list[str]]:
    """The plan, records and shard labels of one leaderboard output folder."""
    path = Path(path)
    try:
        data = json.loads((path / RUNS_JSON).read_text())
    except FileNotFoundError:
        raise PredzooError(f"{path} has no {RUNS_JSON}: not a predzoo leaderboard output") from None
    except ValueError as exc:
        raise PredzooError(f"{path / RUNS_JSON} cannot be read: {exc}") from None
    return (
        Plan.from_json(data["plan"]),
        [RunRecord.from_json(r) for r in data["runs"]],
        list(data.get("shards", [])),
    )


def merge(dirs: Sequence[Path]) -> tuple[Plan, list[RunRecord], list[str]]:
    """Join shard outputs of one leaderboard: the same plan, each run taken from the shard that ran it."""
    if not dirs:
        raise PredzooError("--merge needs at least one leaderboard output folder")
    plan, records, shards = load_output(dirs[0])
    ident = plan.identity()
    found_in(dirs[0], records)
    merged = {r.key: r for r in records}
    for d in dirs[1:]:
        other, recs, more = load_output(d)
        found_in(d, recs)
        theirs = other.identity()
        if theirs != ident:
            differ = ", ".join(k for k in ident if ident[k] != theirs[k])
            raise PredzooError(
                f"{d} comes from another leaderboard than {dirs[0]} (differing: {differ}); "
                "merge only shards of one command line"
            )
        for r in recs:
            mine = merged.get(r.key)
            if mine is None or _RANK.get(r.state, 9) < _RANK.get(mine.state, 9):
                merged[r.key] = r
        shards += [s for s in more if s not in shards]
    ordered = [merged[r.key] for r in plan.runs if r.key in merged]
    return plan, ordered, shards


def found_in(folder: Path, records: Sequence[RunRecord]) -> None:
    """Point each record's ``run_dir`` at its folder under ``folder`` where it is there, so a shard
    output copied off the cluster still gives the merge its ``per_target.npz``; its worker time and
    attempts then come from the run's own ``status.json``, as the wall time's spans do."""
    for r in records:
        here = Path(folder) / "runs" / r.folder
        if here.is_dir():
            r.run_dir = str(here.resolve())
            status = read_json(here / STATUS)
            if status is not None and isinstance(status.get("wall_s"), int | float):
                r.update_from_status(status)
