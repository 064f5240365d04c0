"""nuScenes' scoring maps: drivable areas and lane graphs from the dataroot's ``maps/expansion/<map>.json``,
read through the devkit's ``NuScenesMap`` exactly as its off-road metric reads them."""

from __future__ import annotations

from collections.abc import Callable
from pathlib import Path
from typing import Any

import shapely
from predzoo_plugins.datasets.nuscenes.lane_graph import lane_graph_of

from predzoo.data.lane_graph import MapLaneGraph
from predzoo.errors import DatarootError
from predzoo.evaluation.maps import EvalMaps
from predzoo.scene_config import SceneConfig

#: the devkit's fixed map sizes, width (x) and height (y) in metres (``NuScenesMapExplorer.get_map_mask``).
MAP_DIMS: dict[str, tuple[float, float]] = {
    "singapore-onenorth": (1585.6, 2025.0),
    "singapore-hollandvillage": (2808.3, 2922.9),
    "singapore-queenstown": (3228.6, 3687.1),
    "boston-seaport": (2979.5, 2118.1),
}


def drivable_polygons_of(nusc_map: Any) -> list[shapely.Geometry]:
    """Every polygon of every ``drivable_area`` record of a devkit ``NuScenesMap``, in record order."""
    return [
        nusc_map.extract_polygon(token)
        for record in nusc_map.drivable_area
        for token in record["polygon_tokens"]
    ]


class NuScenesEvalMaps(EvalMaps):
    """:class:`EvalMaps` of a nuScenes-format dataroot: the raster is drawn from the drivable-area
    records in the devkit's order over the map's fixed canvas (:data:`MAP_DIMS`), so even overlapping
    holes come out as in the devkit; a map the devkit does not know gets an unbounded canvas."""

    def __init__(
        self,
        dataroot: str | Path,
        config: SceneConfig | None = None,
        lane_graph: Callable[[str], MapLaneGraph] | None = None,
    ) -> None:
        super().__init__(config, lane_graph)
        self.dataroot = Path(dataroot)
        self._nusc_maps: dict[str, Any] = {}

    @classmethod
    def from_adapter(cls, adapter: Any) -> NuScenesEvalMaps:
        """Scoring maps for the dataroot a ``NuScenesAdapter`` reads, sharing its lane graphs."""
        return cls(adapter.dataroot, adapter.scene, adapter.lane_graph)

    def _nusc_map(self, map_name: str) -> Any:
        if map_name not in self._nusc_maps:
            path = self.dataroot / "maps" / "expansion" / f"{map_name}.json"
            if not path.is_file():
                raise DatarootError(f"map expansion file {path} is missing (map {map_name!r})")
            from nuscenes.map_expansion.map_api import NuScenesMap

            self._nusc_maps[map_name] = NuScenesMap(dataroot=str(self.dataroot), map_name=map_name)
        return self._nusc_maps[map_name]

    def _drivable_polygons(self, map_name: str) -> list[shapely.Geometry]:
        return drivable_polygons_of(self._nusc_map(map_name))

    def _raster_polygons(self, map_name: str) -> list[shapely.Geometry]:
        return self._drivable_polygons(map_name)

    def _canvas(self, map_name: str) -> tuple[float, float] | None:
        return MAP_DIMS.get(map_name)

    def _build_lane_graph(self, map_name: str) -> MapLaneGraph:
        return lane_graph_of(self._nusc_map(map_name), self.config)
