"""The lane graph of a nuScenes map: the devkit's lanes and lane connectors, discretised by its own arcline
rule, through the one graph rule every dataset's lanes go through (:meth:`MapLaneGraph.from_centerlines`)."""

from __future__ import annotations

from typing import Any

import numpy as np

from predzoo.data.lane_graph import MapLaneGraph
from predzoo.scene_config import SceneConfig


def lane_graph_of(nusc_map: Any, config: SceneConfig) -> MapLaneGraph:
    """Discretise, split, connect and flag every lane and lane connector of a devkit ``NuScenesMap``."""
    from nuscenes.map_expansion.arcline_path_utils import discretize_lane

    records = list(nusc_map.lane) + list(nusc_map.lane_connector)
    lanes = {
        r["token"]: np.asarray(discretize_lane(nusc_map.arcline_path_3[r["token"]], config.pose_spacing))
        for r in records
        if nusc_map.arcline_path_3.get(r["token"])
    }
    successors = {t: nusc_map.connectivity.get(t, {}).get("outgoing", []) for t in lanes}
    flags = [
        [nusc_map.extract_polygon(r["polygon_token"]) for r in getattr(nusc_map, layer)]
        for layer in ("stop_line", "ped_crossing")
    ]
    return MapLaneGraph.from_centerlines(nusc_map.map_name, lanes, successors, flags[0], flags[1], config)
