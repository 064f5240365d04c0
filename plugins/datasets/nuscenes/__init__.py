"""nuScenes as a dataset plugin (``--dataset nuscenes``, the default), read through the official devkit.

SUMO-town is written in this format, so the default dataset and real nuScenes share one code path. The
plugin is registered like any third party's; the devkit is imported only when a dataroot is read.
"""

from __future__ import annotations

from predzoo_plugins.datasets.nuscenes.adapter import NuScenesAdapter

from predzoo import hookimpl

__all__ = ["NuScenesAdapter"]


@hookimpl
def predzoo_register_datasets() -> list[type[NuScenesAdapter]]:
    return [NuScenesAdapter]
