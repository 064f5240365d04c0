"""The live view of a leaderboard: one line per run (queued, training with epoch and loss, done, failed).

On a terminal it is a rich table redrawn a few times a second; elsewhere (CI logs, pipes) it prints one
line whenever a run changes state, so a log shows what happened without a flood of redraws.
"""

from __future__ import annotations

import threading
import time
from typing import Any

from rich.console import Console, Group
from rich.live import Live
from rich.table import Table
from rich.text import Text

from predzoo.leaderboard.runner import (
    DONE,
    ELSEWHERE,
    EVALUATING,
    FAILED,
    INTERRUPTED,
    QUEUED,
    STATES,
    TRAINING,
    RunRecord,
    hms,
)

STYLES = {
    QUEUED: "dim",
    TRAINING: "yellow",
    EVALUATING: "cyan",
    DONE: "green",
    FAILED: "bold red",
    INTERRUPTED: "magenta",
    ELSEWHERE: "dim",
}


def describe(rec: RunRecord) -> tuple[str, str, str]:
    """(state, progress, loss/metric) cells of a record."""
    p = rec.progress
    if rec.state == TRAINING:
        if "epochs" not in p:
            return "starting", "", ""
        where = f"epoch {min(p['epoch'] + 1, p['epochs'])}/{p['epochs']}"
        if p.get("steps"):
            where += f" · step {p.get('step', 0)}/{p['steps']}"
        if p.get("stage"):
            where += f" · {p['stage']}"
        if "resumed_at" in p:
            where += f" (resumed at epoch {p['resumed_at']})"
        loss = f"loss {p['loss']:.3f}" if p.get("loss") is not None else ""
        if p.get("val") is not None:
            loss += f" · val minADE_10 {p['val']:.3f}"
        return "training", where, loss
    if rec.state == DONE:
        m = rec.metrics or {}
        note = "done (earlier)" if rec.reused else "done"
        value = f"minADE_10 {m['minADE_10']:.3f}" if "minADE_10" in m else ""
        return note, f"best epoch {rec.best_epoch}" if rec.best_epoch is not None else "", value
    if rec.state == FAILED:
        return "failed", "", (rec.error or "")[:120]
    return rec.state, "", ""


class LeaderboardView:
    """Follow a runner's records; use as a context manager around :meth:`Runner.run`."""

    def __init__(
        self, records: list[RunRecord], console: Console | None = None, live: bool | None = None
    ) -> None:
        self.records = records
        self.console = console or Console()
        self.live = self.console.is_terminal if live is None else live
        self.t0 = time.time()
        self._seen: dict[str, str] = {}
        self._lock = threading.Lock()
        self._live: Live | None = None

    def __enter__(self) -> LeaderboardView:
        if self.live:
            self._live = Live(
                self, console=self.console, refresh_per_second=4, transient=False, vertical_overflow="visible"
            )
            self._live.__enter__()
        return self

    def __exit__(self, *exc: Any) -> None:
        if self._live is not None:
            self._live.__exit__(*exc)
            self._live = None

    def __rich__(self) -> Group:
        return self.render()

    def changed(self, rec: RunRecord) -> None:
        """A record changed; in log mode print a line when its state did."""
        if self.live:
            return
        state, where, value = describe(rec)
        with self._lock:
            if self._seen.get(rec.key) == state:
                return
            self._seen[rec.key] = state
        if rec.state in (QUEUED, ELSEWHERE):
            return
        line = Text(f"[{hms(time.time() - self.t0)}] {rec.name}: ")
        line.append(state, style=STYLES.get(rec.state, ""))
        extra = " · ".join(x for x in (where, value) if x)
        if extra:
            line.append(f" ({extra})")
        self.console.print(line, soft_wrap=True)

    def summary(self) -> str:
        counts: dict[str, int] = {}
        for r in self.records:
            counts[r.state] = counts.get(r.state, 0) + 1
        return " · ".join(f"{counts[s]} {s}" for s in STATES if counts.get(s))

    def render(self) -> Group:
        table = Table(title="predzoo leaderboard", title_justify="left", expand=False)
        for name, justify in (
            ("run", "left"),
            ("state", "left"),
            ("progress", "left"),
            ("loss / metric", "left"),
            ("time", "right"),
        ):
            table.add_column(name, justify=justify)  # type: ignore[arg-type]
        now = time.time()
        for rec in self.records:
            if rec.state == ELSEWHERE:
                continue
            state, where, value = describe(rec)
            if rec.state in (TRAINING, EVALUATING) and rec.started:
                t = hms(now - rec.started)
            else:
                t = hms(rec.wall_s, missing="")
            table.add_row(rec.name, Text(state, style=STYLES.get(rec.state, "")), where, value, t)
        return Group(table, Text(f"{self.summary()} · elapsed {hms(now - self.t0)}", style="bold"))
