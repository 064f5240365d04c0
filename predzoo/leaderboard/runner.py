"""Run a plan's runs, each in its own worker process, a few at a time, and keep score.

Layout of ``--out``: ``runs/<encoder>-<decoder>-seed<s>-<key>/`` per run (the trainer's checkpoints and
``log.jsonl``, ``metrics.json``, plots, ``spec.json``, ``status.json``, ``worker.log``),
``registry.toml`` (what the workers build from) and ``runs.json`` (the plan and every run's record,
rewritten whenever a run changes state, so a killed leaderboard leaves an accurate account).

A run whose folder holds ``metrics.json`` for the same config is finished and never trained again; any
other run is (re)started, and the worker continues from ``last.pt`` when an earlier attempt got that far.
"""

from __future__ import annotations

import dataclasses
import json
import os
import subprocess
import sys
import threading
import time
from collections import deque
from collections.abc import Callable, Iterator, Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

from predzoo import __version__
from predzoo.errors import PredzooError
from predzoo.leaderboard.plan import DataSpec, Plan, Run
from predzoo.leaderboard.worker import LOG, METRICS, SPEC, STATUS, read_json, update_status, write_json
from predzoo.run_config import RunConfig

RUNS_JSON = "runs.json"
#: what the header line of each attempt in ``worker.log`` says after its date ("--- DATE attempt of RUN")
ATTEMPT = " attempt of "
LAUNCHER_ENV = "PREDZOO_LEADERBOARD_LAUNCHER"
LAUNCHERS = ("forkserver", "subprocess")
REGISTRY = "registry.toml"

#: record states, in the order a run goes through them
QUEUED, TRAINING, EVALUATING, DONE, FAILED = "queued", "training", "evaluating", "done", "failed"
INTERRUPTED, ELSEWHERE = "interrupted", "other shard"
#: the same, the most advanced first: a merge of shards keeps the most advanced record of a run, and the
#: report and the live view count them in this order
STATES = (DONE, FAILED, INTERRUPTED, EVALUATING, TRAINING, QUEUED, ELSEWHERE)


def hms(seconds: float | None, missing: str = "–") -> str:
    """A duration as ``H:MM:SS`` (``M:SS`` under an hour), as the report and the live view print it."""
    if seconds is None:
        return missing
    m, sec = divmod(round(seconds), 60)
    h, m = divmod(m, 60)
    return f"{h}:{m:02d}:{sec:02d}" if h else f"{m}:{sec:02d}"


@dataclass
class RunRecord:
    """What is known about one run: its state, live progress, and in the end its metrics or its error."""

    key: str
    encoder: str
    decoder: str
    seed: int
    digest: str | None
    folder: str
    state: str = QUEUED
    error: str | None = None
    #: seconds spent in the worker, summed over attempts.
    wall_s: float | None = None
    attempts: int = 0
    #: finished in an earlier invocation (not trained now).
    reused: bool = False
    metrics: dict[str, float] | None = None
    constant_velocity: dict[str, float] | None = None
    best_epoch: int | None = None
    run_dir: str | None = None
    #: live progress (not part of the stored record)
    progress: dict[str, Any] = field(default_factory=dict)
    started: float | None = None

    @property
    def name(self) -> str:
        return f"{self.encoder}-{self.decoder}-seed{self.seed}"

    def to_json(self) -> dict[str, Any]:
        d = dataclasses.asdict(self)
        d.pop("progress")
        d.pop("started")
        return d

    def update_from_status(self, status: dict[str, Any]) -> None:
        """Worker time and attempts from the run's ``status.json``, the run's own account of them."""
        self.wall_s, self.attempts = status.get("wall_s"), int(status.get("attempts", 0))

    @classmethod
    def from_json(cls, d: dict[str, Any]) -> RunRecord:
        known = {f.name for f in dataclasses.fields(cls)}
        return cls(**{k: v for k, v in d.items() if k in known})

    @classmethod
    def of(cls, run: Run, out: Path | None) -> RunRecord:
        rec = cls(run.key, run.encoder, run.decoder, run.seed, run.digest, run.folder)
        if run.error is not None:
            rec.state, rec.error = FAILED, run.error
        elif out is not None:
            rec.run_dir = str((out / "runs" / run.folder).resolve())
        return rec


def read_finished(run: Run, run_dir: Path) -> dict[str, Any] | None:
    """The ``metrics.json`` of a finished run of this exact config, else ``None``.

    Both configs go through :meth:`RunConfig.from_dict`, so a run finished before a field was added
    (stored without it) matches a plan that has the field at its default.
    """
    data = read_json(run_dir / METRICS)
    if data is None or "metrics" not in data or not isinstance(data.get("run"), dict):
        return None
    try:
        same = RunConfig.from_dict(data["run"]).to_dict() == RunConfig.from_dict(run.config).to_dict()
    except (TypeError, ValueError, PredzooError):
        return None
    return data if same else None


def _load_done(rec: RunRecord, run_dir: Path, data: dict[str, Any]) -> None:
    status = read_json(run_dir / STATUS) or {}
    rec.state, rec.error = DONE, None
    rec.metrics, rec.constant_velocity = data["metrics"], data.get("constant_velocity")
    rec.best_epoch = data.get("best_epoch")
    rec.update_from_status(status)


def write_runs_json(
    path: Path,
    plan: Plan,
    records: list[RunRecord],
    shards: list[str] | None = None,
    commands: Sequence[str] | None = None,
    machines: Sequence[str] | None = None,
) -> None:
    """Write ``runs.json``: the plan, every record, the shards, the command lines that worked on this
    output and the machines they ran on (``commands``, ``machines``; ``None`` keeps those the file
    already lists)."""
    before = read_recorded(path)
    write_json(
        path,
        {
            "predzoo_version": __version__,
            "shards": shards or ["1/1"],
            "commands": list(before["commands"] if commands is None else commands),
            "machines": list(before["machines"] if machines is None else machines),
            "plan": plan.to_json(),
            "runs": [r.to_json() for r in records],
        },
    )


#: the lists of strings ``runs.json`` keeps across sittings (and shards)
RECORDED = ("commands", "machines")


def read_recorded(path: Path) -> dict[str, list[str]]:
    """The command lines and machines a ``runs.json`` lists (empty lists where the file is missing,
    unreadable or older than the key), read once."""
    try:
        data = json.loads(Path(path).read_text())
    except (OSError, ValueError):
        data = {}
    if not isinstance(data, dict):
        data = {}
    out = {}
    for key in RECORDED:
        items = data.get(key, [])
        out[key] = [c for c in items if isinstance(c, str)] if isinstance(items, list) else []
    return out


def prepare_caches(
    data: DataSpec, workers: int = 2, progress: Callable[[str, int, int], None] | None = None
) -> dict[str, Path]:
    """The caches of the train, model-selection and test splits (prepared once, shared by every run)."""
    from predzoo import pipeline

    source = data.source()
    caches: dict[str, Path] = {}
    for role, split in zip(("train", "select", "test"), data.splits, strict=True):
        done = next((p for r, p in caches.items() if getattr(data, r) == split), None)
        caches[role] = done or pipeline.ensure_cache(
            source,
            split,
            workers=workers,
            progress=(lambda d, t, split=split: progress(split, d, t)) if progress else None,
        )
    return caches


class Runner:
    """Start workers, read their events, record outcomes. ``on_change(record)`` feeds the live view."""

    def __init__(
        self,
        plan: Plan,
        out: Path,
        caches: dict[str, Path],
        *,
        jobs: int = 1,
        shard: tuple[int, int] = (1, 1),
        on_change: Callable[[RunRecord], None] | None = None,
        python: str = sys.executable,
        launcher: str | None = None,
        cpus_per_run: int = 1,
        executor: Executor | None = None,
    ) -> None:
        self.plan, self.out, self.caches = plan, Path(out), caches
        self.jobs, self.shard = max(1, jobs), shard
        self.on_change = on_change or (lambda rec: None)
        self.python = python
        self.launcher = launcher or default_launcher()
        #: torch threads of every run: fixed, never derived from ``jobs`` or the machine (see ``_threads``)
        self.cpus_per_run = max(1, cpus_per_run)
        #: where workers run: ``None`` is this machine's process pool; else e.g. a RayExecutor
        self.executor = executor
        mine = {r.key for r in plan.shard(*shard)}
        self.records = [RunRecord.of(r, self.out) for r in plan.runs]
        for rec in self.records:
            if rec.key not in mine:
                rec.state = ELSEWHERE
        self._lock = threading.Lock()

    # -------------------------------------------------------------------------------- bookkeeping

    def save(self) -> None:
        with self._lock:
            write_runs_json(
                self.out / RUNS_JSON, self.plan, self.records, [f"{self.shard[0]}/{self.shard[1]}"]
            )

    def _changed(self, rec: RunRecord) -> None:
        self.on_change(rec)

    def todo(self) -> list[tuple[Run, RunRecord]]:
        """The runs of this shard that are not finished; finished ones are loaded as done."""
        out = []
        for run, rec in zip(self.plan.runs, self.records, strict=True):
            if rec.state == ELSEWHERE or run.error is not None:
                continue
            run_dir = self.out / "runs" / run.folder
            data = read_finished(run, run_dir)
            if data is not None:
                _load_done(rec, run_dir, data)
                rec.reused = True
            else:
                out.append((run, rec))
        return out

    # -------------------------------------------------------------------------------- workers

    def _threads(self) -> int:
        """``--cpus-per-run``, whatever ``--jobs`` and the machine are.

        Why fixed: the thread count sets how gemm and reductions split their sums, so a run with two
        threads differs in the low bits from the same run with one, and training amplifies that into
        different metrics. (It used to be ``cpu_count // jobs``: ``--jobs 1`` and ``--jobs 2`` then
        trained different numbers.)
        """
        return self.cpus_per_run

    def _start(self, run: Run, rec: RunRecord) -> Worker:
        run_dir = (self.out / "runs" / run.folder).resolve()
        run_dir.mkdir(parents=True, exist_ok=True)
        spec = {
            "key": run.key,
            "run": run.config,
            "caches": {k: str(Path(v).resolve()) for k, v in self.caches.items()},
            "data": dataclasses.asdict(self.plan.data),
            "device": self.plan.device,
            "threads": self._threads(),
            "provenance": run.provenance,
        }
        write_json(run_dir / SPEC, spec)
        env = {
            **os.environ,
            "PREDZOO_REGISTRY": str((self.out / REGISTRY).resolve()),
            "PYTHONUNBUFFERED": "1",
            "OMP_NUM_THREADS": str(self._threads()),
        }
        with open(run_dir / LOG, "a") as log:
            log.write(f"--- {time.strftime('%Y-%m-%d %H:%M:%S')}{ATTEMPT}{run.name} ({self.launcher})\n")
        if self.executor is not None:
            worker = self.executor.start(run_dir / SPEC, env)
            rec.state = QUEUED  # until the worker's first event: the scheduler may hold it back
        else:
            worker = (ForkserverWorker if self.launcher == "forkserver" else SubprocessWorker)(
                run_dir / SPEC, env, self.python
            )
            rec.state = TRAINING
        rec.started, rec.progress = time.time(), {}
        rec.error = None
        return worker

    def _read(self, worker: Worker, rec: RunRecord) -> None:
        """Follow a worker's events (in a thread) and update its record's live progress."""
        for ev in worker.events():
            kind = ev.get("event")
            p = rec.progress
            if kind == "start":
                rec.state = TRAINING
                p.update(epochs=ev["epochs"], epoch=ev["start_epoch"], steps=ev["steps_per_epoch"], step=0)
            elif kind == "resumed":
                p["resumed_at"] = ev["epoch"]
            elif kind == "step":
                p.update(epoch=ev["epoch"], step=ev["step"] + 1, stage=ev["stage"], loss=ev.get("total"))
            elif kind == "epoch":
                p.update(
                    epoch=ev["epoch"] + 1, step=0, val=ev.get("val_minADE_10"), loss=ev.get("train_total")
                )
            elif kind == "evaluate":
                rec.state = EVALUATING
            elif kind == "failed":
                rec.error = ev.get("error")
            self._changed(rec)

    def _finish(self, run: Run, rec: RunRecord, rc: int, worker: Worker | None = None) -> None:
        run_dir = self.out / "runs" / run.folder
        data = read_finished(run, run_dir)
        status = read_json(run_dir / STATUS) or {}
        if rc == 0 and data is not None:
            _load_done(rec, run_dir, data)
        elif rc == 130 or status.get("state") == INTERRUPTED:
            rec.state = INTERRUPTED
        else:
            rec.state = FAILED
            rec.error = status.get("error") if status.get("state") == FAILED else rec.error
            if not rec.error and worker is not None and worker.error:
                rec.error = worker.error
                update_status(run_dir, state=FAILED, error=rec.error)
            if not rec.error:
                how = f"killed by signal {-rc}" if rc < 0 else f"exited with status {rc}"
                rec.error = (
                    f"worker {how}; last lines of {run_dir / 'worker.log'}: {_tail(run_dir / 'worker.log')}"
                )
                update_status(run_dir, state=FAILED, error=rec.error)
            rec.update_from_status(status)
        self._changed(rec)

    def run(self) -> list[RunRecord]:
        """Run every unfinished run of this shard; returns every record (all shards' runs, in plan order)."""
        self.out.mkdir(parents=True, exist_ok=True)
        (self.out / REGISTRY).write_text(self.plan.registry_text)
        queue = deque(self.todo())
        if self.executor is not None and queue:
            self.executor.open()
        for rec in self.records:
            self._changed(rec)
        self.save()
        running: dict[str, tuple[Run, RunRecord, Worker, threading.Thread]] = {}
        try:
            while queue or running:
                while queue and len(running) < self.jobs:
                    run, rec = queue.popleft()
                    worker = self._start(run, rec)
                    reader = threading.Thread(target=self._read, args=(worker, rec), daemon=True)
                    reader.start()
                    running[run.key] = (run, rec, worker, reader)
                    self._changed(rec)
                    self.save()
                for key, (run, rec, worker, reader) in list(running.items()):
                    rc = worker.poll()
                    if rc is None:
                        continue
                    reader.join(timeout=5)
                    del running[key]
                    self._finish(run, rec, rc, worker)
                    self.save()
                time.sleep(0.1)
        except BaseException:
            for _run, rec, worker, _ in running.values():
                worker.stop()
                rec.state = INTERRUPTED
                self._changed(rec)
            self.save()
            raise
        finally:
            if self.executor is not None:
                self.executor.close()
        return self.records


# ------------------------------------------------------------------------------------------ launchers


def default_launcher() -> str:
    """``forkserver`` where the platform has it (imports paid once), else ``subprocess``.

    ``$PREDZOO_LEADERBOARD_LAUNCHER`` picks one explicitly.
    """
    import multiprocessing

    choice = os.environ.get(LAUNCHER_ENV, "").strip()
    if choice:
        if choice not in LAUNCHERS:
            raise PredzooError(f"${LAUNCHER_ENV}={choice!r}: choose one of {', '.join(LAUNCHERS)}")
        return choice
    return "forkserver" if "forkserver" in multiprocessing.get_all_start_methods() else "subprocess"


class Executor:
    """Runs workers somewhere other than this machine's process pool (:mod:`~predzoo.leaderboard.ray_executor`)."""

    def open(self) -> None:
        """Connect (or start a local cluster); called once, before the first worker."""

    def start(self, spec: Path, env: dict[str, str]) -> Worker:
        raise NotImplementedError

    def close(self) -> None:
        """Disconnect (and stop a cluster this executor started)."""


class Worker:
    """A running worker process: its exit status, its events, and a way to stop it."""

    #: why it ended, when the exit status alone cannot say (a scheduler's error)
    error: str | None = None

    def poll(self) -> int | None:
        """The exit status (negative: killed by that signal), or ``None`` while it runs."""
        raise NotImplementedError

    def events(self) -> Iterator[dict[str, Any]]:
        """The worker's events until it exits."""
        raise NotImplementedError

    def stop(self) -> None:
        """SIGTERM (the worker records itself as interrupted), then SIGKILL after 15 s."""
        raise NotImplementedError


class SubprocessWorker(Worker):
    """``python -m predzoo.leaderboard.worker spec.json``; events are JSON lines on its stdout."""

    def __init__(self, spec: Path, env: dict[str, str], python: str) -> None:
        with open(spec.parent / LOG, "a") as log:
            self.proc = subprocess.Popen(
                [python, "-m", "predzoo.leaderboard.worker", str(spec)],
                stdout=subprocess.PIPE,
                stderr=log,
                stdin=subprocess.DEVNULL,
                text=True,
                env=env,
            )

    def poll(self) -> int | None:
        return self.proc.poll()

    def events(self) -> Iterator[dict[str, Any]]:
        assert self.proc.stdout is not None
        for line in self.proc.stdout:
            if line.startswith("{"):
                try:
                    yield json.loads(line)
                except ValueError:
                    continue

    def stop(self) -> None:
        if self.proc.poll() is None:
            self.proc.terminate()
            try:
                self.proc.wait(timeout=15)
            except subprocess.TimeoutExpired:
                self.proc.kill()
                self.proc.wait()


class ForkserverWorker(Worker):
    """A process forked by the forkserver, which has the slow imports done; events come through a pipe."""

    def __init__(self, spec: Path, env: dict[str, str], python: str) -> None:
        import multiprocessing

        from predzoo.leaderboard.worker import PRELOAD, child

        ctx = multiprocessing.get_context("forkserver")
        ctx.set_forkserver_preload(list(PRELOAD))
        self.recv, send = ctx.Pipe(duplex=False)
        self.proc = ctx.Process(
            target=child, args=(str(spec), env, os.getcwd(), send), name=spec.parent.name, daemon=False
        )
        self.proc.start()
        send.close()  # the child holds the only writer: EOF when it exits

    def poll(self) -> int | None:
        return self.proc.exitcode

    def events(self) -> Iterator[dict[str, Any]]:
        while True:
            try:
                yield self.recv.recv()
            except (EOFError, OSError):
                return

    def stop(self) -> None:
        if self.proc.exitcode is None:
            self.proc.terminate()
            self.proc.join(timeout=15)
            if self.proc.exitcode is None:
                self.proc.kill()
                self.proc.join()


def _tail(path: Path, lines: int = 3) -> str:
    """The last ``lines`` lines the latest attempt logged (after its ``--- … attempt of`` header)."""
    try:
        text = [ln for ln in path.read_text(errors="replace").splitlines() if ln.strip()]
    except OSError:
        return "(no log)"
    headers = [i for i, ln in enumerate(text) if ln.startswith("--- ") and ATTEMPT in ln]
    mine = text[headers[-1] + 1 :] if headers else text
    if not mine:
        return "(nothing: the worker died before it could log; the leaderboard's own stderr may say why)"
    return " | ".join(mine[-lines:])
