"""``--executor ray``: each leaderboard run as a Ray task, on an existing cluster or a local one.

The runner's bookkeeping does not change: the same run folders, ``status.json``, resume from
``last.pt``, reuse of finished runs by key, and failure reporting. What changes is where a worker runs:
a Ray task (``num_cpus = --cpus-per-run``, ``num_gpus = --gpus-per-run``) that calls
:func:`predzoo.leaderboard.worker.run_scheduled`, in a fresh worker process per run (``max_calls=1``: a
crash, an out-of-memory kill or a stuck CUDA context takes one run down, as with the process pool) and
never retried by Ray (the leaderboard's own rerun is the retry). Events come back through
``events.jsonl`` in the run folder, so the run folders (``--out``) and the caches (``$PREDZOO_HOME``)
must be on a file system every node sees.

Ray is an optional extra: ``pip install 'predzoo[ray]'``.
"""

from __future__ import annotations

import json
import os
import socket
import time
from collections.abc import Iterator
from pathlib import Path
from typing import Any

from predzoo.errors import PredzooError
from predzoo.leaderboard.runner import Executor, Worker
from predzoo.leaderboard.worker import EVENTS

#: how often a worker's events file and its task are polled (seconds)
POLL_S = 0.2


def import_ray() -> Any:
    """The ``ray`` module, or a one-line error that says how to get it."""
    try:
        import ray
    except ImportError:
        raise PredzooError(
            "--executor ray needs Ray, an optional extra: pip install 'predzoo[ray]'"
        ) from None
    return ray


def parse_address(address: str) -> tuple[str, int] | None:
    """``host:port`` (``ray://host:port`` for Ray Client) → (host, port); ``auto`` / ``local`` → ``None``."""
    text = address.strip()
    if text in ("auto", "local", ""):
        return None
    text = text.removeprefix("ray://")
    host, sep, port = text.rpartition(":")
    if not sep or not host or not port.isdigit():
        raise PredzooError(f"--ray-address {address!r}: expected host:port, ray://host:port or auto")
    return host.strip("[]"), int(port)


def check_reachable(address: str, timeout: float = 3.0) -> None:
    """A TCP connection to the address opens (``auto`` is left to Ray), else a one-line error.

    Why up front: ``ray.init`` on a wrong address retries for a long time before it fails.
    """
    hp = parse_address(address)
    if hp is None:
        return
    try:
        socket.create_connection(hp, timeout=timeout).close()
    except OSError as exc:
        raise PredzooError(
            f"--ray-address {address}: no Ray cluster answers there ({exc.strerror or exc})"
        ) from None


class RayExecutor(Executor):
    """Submit runs as Ray tasks; connect to ``address`` or start a local Ray with ``num_cpus``."""

    def __init__(
        self,
        address: str | None = None,
        *,
        cpus_per_run: int = 1,
        gpus_per_run: float = 0.0,
        num_cpus: int | None = None,
    ) -> None:
        self.address = address
        self.cpus_per_run, self.gpus_per_run = max(1, cpus_per_run), max(0.0, gpus_per_run)
        self.num_cpus = num_cpus
        self.ray = import_ray()
        self._started = False
        self._task: Any = None

    def capacity(self) -> int:
        """How many runs the cluster holds at once (for the default ``--jobs``)."""
        res = self.ray.cluster_resources()
        fit = int(res.get("CPU", 1) // self.cpus_per_run)
        if self.gpus_per_run:
            fit = min(fit, int(res.get("GPU", 0) // self.gpus_per_run))
        return max(1, fit)

    def open(self) -> None:
        ray = self.ray
        if not ray.is_initialized():
            kwargs: dict[str, Any] = {"include_dashboard": False, "log_to_driver": False}
            if self.address:
                kwargs["address"] = self.address
            else:  # a local cluster, just for this leaderboard
                kwargs["num_cpus"] = self.num_cpus or max(os.cpu_count() or 1, self.cpus_per_run)
                if self.gpus_per_run:
                    kwargs["num_gpus"] = _local_gpus()
            ray.init(**kwargs)
            self._started = True
        self._task = ray.remote(
            num_cpus=self.cpus_per_run, num_gpus=self.gpus_per_run, max_calls=1, max_retries=0
        )(_run_task)

    def start(self, spec: Path, env: dict[str, str]) -> Worker:
        if self._task is None:
            self.open()
        return RayWorker(self.ray, self._task, spec, env)

    def close(self) -> None:
        if self._started and self.ray.is_initialized():
            self.ray.shutdown()
        self._started, self._task = False, None


def _local_gpus() -> int:
    try:
        import torch

        return torch.cuda.device_count()
    except ImportError:  # pragma: no cover - torch is a dependency
        return 0


def _run_task(spec_path: str, env: dict[str, str], cwd: str) -> int:
    """The Ray task: one run, in its own worker process (``max_calls=1``)."""
    from predzoo.leaderboard.worker import run_scheduled

    return run_scheduled(spec_path, env, cwd)


class RayWorker(Worker):
    """One submitted task: its exit status from ``ray.get``, its events from ``events.jsonl``."""

    def __init__(self, ray: Any, task: Any, spec: Path, env: dict[str, str]) -> None:
        self.ray = ray
        self.events_path = spec.parent / EVENTS
        self.offset = self.events_path.stat().st_size if self.events_path.exists() else 0
        # only what the run needs travels: the registry, threads, unbuffered output
        keep = ("PREDZOO_", "OMP_NUM_THREADS", "PYTHONUNBUFFERED", "CUDA_VISIBLE_DEVICES")
        sent = {k: v for k, v in env.items() if k.startswith(keep)}
        self.ref = task.remote(str(spec), sent, os.getcwd())
        self.code: int | None = None

    def poll(self) -> int | None:
        if self.code is not None:
            return self.code
        ready, _ = self.ray.wait([self.ref], timeout=0)
        if not ready:
            return None
        exc = self.ray.exceptions
        try:
            self.code = int(self.ray.get(self.ref))
        except exc.TaskCancelledError:
            self.code = 130
        except exc.RayError as e:  # the worker process died (OOM, signal) or the node went away
            self.error = f"Ray task failed: {type(e).__name__}: {str(e).strip().splitlines()[0][:300]}"
            self.code = 1
        return self.code

    def events(self) -> Iterator[dict[str, Any]]:
        pos = self.offset
        while True:
            done = self.poll() is not None
            try:
                with open(self.events_path, "rb") as fh:
                    fh.seek(pos)
                    chunk = fh.read()
            except FileNotFoundError:
                chunk = b""
            # only whole lines: a line being written is read on the next pass
            whole = chunk[: chunk.rfind(b"\n") + 1]
            pos += len(whole)
            for line in whole.decode(errors="replace").splitlines():
                try:
                    yield json.loads(line)
                except ValueError:
                    continue
            if done and not whole:
                return
            time.sleep(POLL_S)

    def stop(self) -> None:
        if self.poll() is None:
            self.ray.cancel(self.ref)  # KeyboardInterrupt in the task: it records itself interrupted
            deadline = time.time() + 15
            while self.poll() is None and time.time() < deadline:
                time.sleep(POLL_S)
            if self.poll() is None:
                self.ray.cancel(self.ref, force=True)
