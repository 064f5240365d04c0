"""SUMO-town: predzoo's default dataset, real SUMO traffic written as a nuScenes-format dataroot.

``synthesize(out, preset, seed)`` builds (or reuses) the dataroot; ``realism_report(dataroot)`` measures
it through the devkit. See ``docs/sumo-town.md``. ``simulate_town`` is the format-free part (networks,
demand, SUMO, poses) that other writers build on: the AV2 plugin writes the same towns as AV2 scenarios.
"""

from __future__ import annotations

from .cli import main
from .presets import PRESETS, Preset
from .realism import format_report, realism_report
from .synth import (
    STAMP,
    VERSION,
    TownMap,
    build_dataroot,
    check_preset,
    last_run_info,
    read_stamp,
    simulate_town,
    synthesize,
)
from .tools import SumoError

__all__ = [
    "PRESETS",
    "STAMP",
    "VERSION",
    "Preset",
    "SumoError",
    "TownMap",
    "build_dataroot",
    "check_preset",
    "format_report",
    "last_run_info",
    "main",
    "read_stamp",
    "realism_report",
    "simulate_town",
    "synthesize",
]
