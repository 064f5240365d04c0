"""TensorBoard event files next to ``log.jsonl``, when the optional ``tensorboard`` package is installed.

``pip install "predzoo[tensorboard]"`` turns it on; without the package :func:`open_event_log` returns
``None`` and training writes ``log.jsonl`` and ``curves.png`` only. Each epoch record is written with the
epoch as the step, so a resumed run continues the same curves (``purge_step`` drops anything a killed
run wrote past its last checkpoint).
"""

from __future__ import annotations

import importlib.util
from collections.abc import Mapping
from pathlib import Path
from typing import Any

#: the run-folder sub-folder holding the event files.
EVENTS_DIR = "tensorboard"


def tensorboard_available() -> bool:
    return importlib.util.find_spec("tensorboard") is not None


class EventLog:
    """Scalars of each epoch record under ``train/…``, ``val/…`` and ``time/…`` tags."""

    def __init__(self, run_dir: Path, start_epoch: int = 0) -> None:
        from torch.utils.tensorboard import SummaryWriter

        self.writer = SummaryWriter(str(run_dir / EVENTS_DIR), purge_step=start_epoch or None)

    def epoch(self, record: Mapping[str, Any]) -> None:
        step = int(record["epoch"])
        for key, value in record.items():
            if key == "epoch" or not isinstance(value, (int, float)) or isinstance(value, bool):
                continue
            group, _, name = key.partition("_")
            tag = f"{group}/{name}" if group in ("train", "val") else f"other/{key}"
            if key.endswith("_seconds"):
                tag = f"time/{key}"
            self.writer.add_scalar(tag, float(value), step)
        self.writer.flush()

    def close(self) -> None:
        self.writer.close()


def open_event_log(run_dir: Path, start_epoch: int = 0) -> EventLog | None:
    """An :class:`EventLog` for ``run_dir``, or ``None`` without the ``tensorboard`` package."""
    return EventLog(run_dir, start_epoch) if tensorboard_available() else None
