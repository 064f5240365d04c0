"""A one-line description of the machine a job runs on, for reports.

Timings and wall clocks mean little without the machine that made them (a 2-core VM and a workstation
differ tenfold), so the leaderboard records it beside its command lines, once per sitting.
"""

from __future__ import annotations

import os
import platform
from collections import Counter
from pathlib import Path


def _cpu_model() -> str | None:
    try:
        for line in Path("/proc/cpuinfo").read_text().splitlines():
            if line.startswith("model name"):
                return " ".join(line.split(":", 1)[1].split())
    except OSError:
        pass
    return platform.processor() or None


def _memory_gib() -> float | None:
    try:
        return os.sysconf("SC_PAGE_SIZE") * os.sysconf("SC_PHYS_PAGES") / 2**30
    except (AttributeError, OSError, ValueError):
        return None


def _usable_cpus() -> int:
    try:
        return len(os.sched_getaffinity(0))
    except AttributeError:  # not Linux
        return os.cpu_count() or 1


def _gpus() -> str:
    try:
        import torch
    except ImportError:
        return "no GPU"
    if not torch.cuda.is_available():
        return "no GPU"
    counts = Counter(torch.cuda.get_device_name(i) for i in range(torch.cuda.device_count()))
    return ", ".join(f"{n} × {name}" for name, n in counts.items())


def describe() -> str:
    """E.g. ``Linux x86_64, 2 CPUs (AMD EPYC 7B13), 23.5 GiB memory, no GPU``."""
    model = _cpu_model()
    memory = _memory_gib()
    parts = [
        f"{platform.system()} {platform.machine()}",
        f"{_usable_cpus()} CPUs" + (f" ({model})" if model else ""),
    ]
    if memory is not None:
        parts.append(f"{memory:.1f} GiB memory")
    parts.append(_gpus())
    return ", ".join(parts)
