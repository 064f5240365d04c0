"""One leaderboard run in its own process.

A separate process per run means a crash, an out-of-memory kill or a stuck CUDA context takes down one
run, not the leaderboard. The worker trains (continuing from ``last.pt`` when an earlier attempt was
killed), evaluates the best checkpoint on the test split (``metrics.json``), and keeps ``status.json``
up to date. It sends one event (a dict) per trainer event to the parent's live view; everything else
(warnings, tracebacks) goes to ``worker.log`` in the run folder.

Two ways in, the same work:

- :func:`child`, the target of a ``multiprocessing`` *forkserver* process: the forkserver imports torch,
  torch-geometric and the devkit once (:data:`PRELOAD`) and forks a fresh process per run, so a run
  starts in milliseconds instead of the seconds those imports take. Events go through a pipe.
- ``python -m predzoo.leaderboard.worker RUN_DIR/spec.json``: a plain subprocess (where there is no
  forkserver, or to rerun one run by hand). Events are JSON lines on stdout.

Exit status: 0 done, 1 failed (the error is in ``status.json``), 3 the run folder is locked by another
worker, 130 interrupted (resume later).
"""

from __future__ import annotations

import json
import os
import signal
import sys
import time
import traceback
from collections.abc import Callable, Iterator, Sequence
from contextlib import contextmanager, suppress
from pathlib import Path
from typing import Any

SPEC, STATUS, METRICS, LOCK, LOG = "spec.json", "status.json", "metrics.json", ".lock", "worker.log"


#: what the forkserver imports once for every run it forks: the slow imports of a run, and every
#: predzoo module a run uses, so that all runs of a sweep run the code as it was when the sweep started
#: (a checkout edited mid-sweep would otherwise mix old modules, imported here, with new ones read from
#: disk in each run).
def _builtin_plugins() -> tuple[str, ...]:
    """The modules of predzoo's own plugins: each package its entry points name and every module in it
    (a run may import one lazily, a dataset's scoring maps say), so a new one needs no edit here."""
    import importlib.util
    import pkgutil
    from importlib.metadata import entry_points

    from predzoo.registry.plugin_manager import ENTRY_POINT_GROUP

    found = entry_points(group=ENTRY_POINT_GROUP)
    roots = sorted({ep.value for ep in found if ep.dist is not None and ep.dist.name == "predzoo"})
    names = set(roots)
    for root in roots:
        spec = importlib.util.find_spec(root)
        if spec is not None and spec.submodule_search_locations:
            names.update(m.name for m in pkgutil.walk_packages(spec.submodule_search_locations, f"{root}."))
    return tuple(sorted(names))


PRELOAD = (
    "torch",
    "torch_geometric",
    "nuscenes.map_expansion.map_api",  # the devkit's maps score every nuScenes-format run
    "predzoo.leaderboard",
    "predzoo.training.trainer",
    "predzoo.evaluation.scoring",
    "predzoo.evaluation.evaluate",
    "predzoo.pipeline",
    "predzoo.plots",
    "predzoo.registry",
    *_builtin_plugins(),
)
#: at most one ``step`` event per this many seconds reaches the parent.
STEP_EVERY_S = 0.5


def read_json(path: Path) -> dict[str, Any] | None:
    """The JSON object at ``path``, or ``None`` when it is missing or half written."""
    try:
        data = json.loads(path.read_text())
    except (OSError, ValueError):
        return None
    return data if isinstance(data, dict) else None


def write_json(path: Path, data: dict[str, Any]) -> None:
    """Write through a temporary name, so a reader never sees half a file."""
    tmp = path.with_name(f".{path.name}.{os.getpid()}.tmp")
    tmp.write_text(json.dumps(data, indent=1, default=str))
    os.replace(tmp, path)


#: files a training attempt rewrites as it goes (each epoch): their modification times date its last sign
#: of life where its log has no ``finished_at`` (logs written before it had one). The trainer's
#: ``HISTORY``, ``LAST`` and ``BEST``, named here, not imported: this module loads before torch.
TRAINING_OUTPUTS = ("log.jsonl", "last.pt", "best.pt")


def killed_attempt(run_dir: Path, status: dict[str, Any]) -> list[float] | None:
    """``[start, end]`` of an attempt that was killed without a word (state still ``running``: SIGKILL,
    a lost machine), closed at its last sign of life; ``None`` otherwise.

    That is the ``finished_at`` of its last epoch when the log dates its epochs, since a run folder copied
    to another machine or kept in git (a sweep over several sittings) gets new modification times; an
    attempt killed within its first epoch then leaves no span. A log without dates (written before they
    were kept) falls back to the last time training wrote its log or checkpoints.
    Only called under the run's lock, so a ``running`` state is never a live process's.
    """
    start = status.get("started")
    if status.get("state") != "running" or not isinstance(start, int | float):
        return None
    logged = _epoch_end_times(run_dir / TRAINING_OUTPUTS[0])
    if logged:  # an attempt killed before its first epoch ended leaves no span
        end = max((t for t in logged if t >= start), default=start)
    else:
        written = [p.stat().st_mtime for p in map(run_dir.joinpath, TRAINING_OUTPUTS) if p.is_file()]
        end = max(written, default=start)
    return [float(start), end] if end > start else None


def _epoch_end_times(log: Path) -> list[float]:
    """The ``finished_at`` of every epoch record in a training log (unreadable lines are skipped)."""
    if not log.is_file():
        return []
    times = []
    for line in log.read_text().splitlines():
        with suppress(ValueError):
            record = json.loads(line)
            if isinstance(record, dict) and isinstance(record.get("finished_at"), int | float):
                times.append(float(record["finished_at"]))
    return times


def update_status(run_dir: Path, **fields: Any) -> dict[str, Any]:
    status = read_json(run_dir / STATUS) or {}
    status.update(fields)
    write_json(run_dir / STATUS, status)
    return status


def _print_json(event: dict[str, Any]) -> None:
    print(json.dumps(event, default=str), flush=True)


#: where :func:`emit` sends events: stdout lines, or the pipe to the parent in a forkserver child.
_sink: Callable[[dict[str, Any]], None] = _print_json


def emit(event: dict[str, Any]) -> None:
    """Tell the parent; a parent that has gone away is no reason to stop training."""
    with suppress(OSError, ValueError):
        _sink(event)


class _Events:
    """Trainer events → stdout lines, steps throttled."""

    def __init__(self) -> None:
        self.last_step = 0.0

    def __call__(self, event: dict[str, Any]) -> None:
        if event["event"] == "step":
            now = time.monotonic()
            if now - self.last_step < STEP_EVERY_S:
                return
            self.last_step = now
        emit(event)


@contextmanager
def _locked(run_dir: Path) -> Iterator[bool]:
    """An exclusive lock on the run folder (released by the OS however the process ends)."""
    try:
        import fcntl
    except ImportError:  # not POSIX: no lock
        yield True
        return
    with open(run_dir / LOCK, "w") as fh:
        try:
            fcntl.flock(fh, fcntl.LOCK_EX | fcntl.LOCK_NB)
        except OSError:
            yield False
            return
        yield True


def _die_with_parent() -> None:
    """On Linux, get SIGTERM when the leaderboard dies, rather than train on as an orphan."""
    if sys.platform.startswith("linux"):
        try:
            import ctypes

            ctypes.CDLL(None, use_errno=True).prctl(1, signal.SIGTERM)  # PR_SET_PDEATHSIG
        except (OSError, AttributeError):
            pass


def _interrupt(signum: int, frame: Any) -> None:
    raise KeyboardInterrupt


def work(spec: dict[str, Any], run_dir: Path) -> dict[str, Any]:
    """Train (or continue) and evaluate one run; returns its metrics."""
    import torch

    from predzoo.checkpoints import LAST
    from predzoo.leaderboard.plan import DataSpec
    from predzoo.pipeline import score_run
    from predzoo.run_config import RunConfig
    from predzoo.training.trainer import train

    if spec.get("threads"):
        torch.set_num_threads(int(spec["threads"]))
    run = RunConfig.from_dict(spec["run"])
    caches = {k: Path(v) for k, v in spec["caches"].items()}
    source = DataSpec(**spec["data"]).source()
    train(
        run,
        caches["train"],
        caches["select"],
        run_dir,
        resume=(run_dir / LAST).exists(),
        device=spec.get("device", "cpu"),
        on_event=_Events(),
    )
    emit({"event": "evaluate"})
    metrics, _ = score_run(run_dir, caches["test"], source, device=spec.get("device", "cpu"))
    return metrics


def run_spec(spec_path: Path) -> int:
    """Do the run described by ``spec_path`` (in the run folder); returns the exit status."""
    run_dir = spec_path.parent
    spec = json.loads(spec_path.read_text())
    _die_with_parent()
    with suppress(ValueError):  # not the main thread (some schedulers): their own cancel applies
        signal.signal(signal.SIGTERM, _interrupt)
        signal.signal(signal.SIGINT, _interrupt)
    with _locked(run_dir) as ok:
        if not ok:
            emit({"event": "failed", "error": f"another process is already running {run_dir.name}"})
            return 3
        before = read_json(run_dir / STATUS) or {}
        attempts, wall = int(before.get("attempts", 0)) + 1, float(before.get("wall_s") or 0.0)
        spans = [list(map(float, s)) for s in before.get("spans") or []]  # every attempt's [start, end]
        killed = killed_attempt(run_dir, before)
        if killed is not None:
            spans.append(killed)
            wall += killed[1] - killed[0]
        started = time.time()
        update_status(
            run_dir,
            key=spec["key"],
            state="running",
            attempts=attempts,
            error=None,
            pid=os.getpid(),
            started=started,
            spans=spans,
            wall_s=wall,
        )
        t0 = time.perf_counter()

        def record_end(state: str, **fields: Any) -> float:
            seconds = wall + time.perf_counter() - t0
            now = time.time()
            update_status(run_dir, state=state, wall_s=seconds, spans=[*spans, [started, now]], **fields)
            return seconds

        try:
            metrics = work(spec, run_dir)
        except KeyboardInterrupt:
            record_end("interrupted")
            emit({"event": "interrupted"})
            return 130
        except Exception as exc:
            error = f"{type(exc).__name__}: {exc}"
            traceback.print_exc()
            record_end("failed", error=error, finished=time.time())
            emit({"event": "failed", "error": error})
            return 1
        seconds = record_end("done", finished=time.time())
        emit({"event": "done", "wall_s": seconds, "minADE_10": metrics.get("minADE_10")})
    return 0


def child(spec_path: str, env: dict[str, str], cwd: str, conn: Any) -> None:
    """Forkserver entry point: take the parent's environment, log to ``worker.log``, send events to ``conn``."""
    global _sink
    os.environ.clear()
    os.environ.update(env)
    os.chdir(cwd)
    fd = os.open(Path(spec_path).parent / LOG, os.O_WRONLY | os.O_APPEND | os.O_CREAT, 0o644)
    sys.stdout.flush()
    sys.stderr.flush()
    os.dup2(fd, 1)
    os.dup2(fd, 2)
    os.close(fd)
    _sink = conn.send
    try:
        code = run_spec(Path(spec_path))
    finally:
        sys.stdout.flush()
        sys.stderr.flush()
        conn.close()
    sys.exit(code)


#: where a scheduler-run worker (Ray) appends its events, one JSON line each; the leaderboard tails it.
EVENTS = "events.jsonl"


def run_scheduled(spec_path: str, env: dict[str, str], cwd: str) -> int:
    """Entry point of a worker started by a scheduler (a Ray task): events go to ``events.jsonl``.

    The run folder must be on a file system the leaderboard sees too (it is on one machine, and on a
    cluster the caches and run folders already have to be shared).
    """
    global _sink
    os.environ.update(env)
    with suppress(OSError):
        os.chdir(cwd)
    run_dir = Path(spec_path).parent
    with open(run_dir / LOG, "a") as log, open(run_dir / EVENTS, "a") as events:

        def to_file(event: dict[str, Any]) -> None:
            events.write(json.dumps(event, default=str) + "\n")
            events.flush()

        _sink = to_file
        with _redirected(log):
            return run_spec(Path(spec_path))


@contextmanager
def _redirected(log: Any) -> Iterator[None]:
    """stdout and stderr (the file descriptors: C libraries too) into ``log`` for the duration."""
    sys.stdout.flush()
    sys.stderr.flush()
    saved = os.dup(1), os.dup(2)
    os.dup2(log.fileno(), 1)
    os.dup2(log.fileno(), 2)
    try:
        yield
    finally:
        sys.stdout.flush()
        sys.stderr.flush()
        os.dup2(saved[0], 1)
        os.dup2(saved[1], 2)
        os.close(saved[0])
        os.close(saved[1])


def main(argv: Sequence[str] | None = None) -> int:
    args = list(sys.argv[1:] if argv is None else argv)
    if len(args) != 1:
        print(__doc__, file=sys.stderr)
        return 2
    return run_spec(Path(args[0]))


if __name__ == "__main__":
    sys.exit(main())
