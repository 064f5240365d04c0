"""SUMO-town: predzoo's default dataset, real SUMO traffic written as a nuScenes-format dataroot.

``synthesize(out, preset, seed)`` builds (or reuses) the dataroot; ``realism_report(dataroot)`` measures
it through the devkit. See ``docs/sumo-town.md``.
"""

from __future__ import annotations

from .cli import main
from .presets import PRESETS, Preset
from .realism import format_report, realism_report
from .synth import STAMP, VERSION, last_run_info, read_stamp, synthesize
from .tools import SumoError

__all__ = [
    "PRESETS",
    "STAMP",
    "VERSION",
    "Preset",
    "SumoError",
    "format_report",
    "last_run_info",
    "main",
    "read_stamp",
    "realism_report",
    "synthesize",
]
