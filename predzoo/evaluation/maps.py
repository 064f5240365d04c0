"""Frames and map geometry that the metrics need: agent ↔ global coordinates, drivable areas, lane poses.

The agent frame is the devkit's ``in_agent_frame``: ``local = R(π/2 − yaw) · (global − xy)``, with
``origin = (x, y, yaw)`` the target's global pose (:mod:`predzoo.schema`). :func:`local_to_global` is
``nuscenes.prediction.helper.convert_local_coords_to_global`` written for batches (the same rotation
angle, ``−(π/2 − yaw)``, so results agree with the devkit to rounding).

:class:`EvalMaps` keeps what a map contributes to scoring, computed once per map: the union of its
drivable-area polygons, prepared for vectorised ``shapely.contains_xy``; the devkit's drivable-area mask
(:class:`~predzoo.evaluation.raster.DrivableRaster`, only its drivable window, bit-packed); and its
:class:`MapLaneGraph` with a KD-tree over the lane poses. Which files a map comes from is the dataset
plugin's business (a subclass), not the core's.
"""

from __future__ import annotations

from collections.abc import Callable, Mapping

import numpy as np
import shapely
from scipy.spatial import cKDTree

from predzoo.data.lane_graph import MapLaneGraph
from predzoo.errors import DatarootError
from predzoo.evaluation.raster import DrivableRaster
from predzoo.geometry import polygon_union
from predzoo.scene_config import SceneConfig


def _rotation(origin: np.ndarray, inverse: bool) -> tuple[np.ndarray, np.ndarray]:
    """cos, sin of the devkit's rotation angle (π/2 − yaw), negated for local → global."""
    angle = np.pi / 2 - np.asarray(origin, np.float64)[..., 2]
    if inverse:
        angle = -angle
    return np.cos(angle), np.sin(angle)


def _broadcast(origin: np.ndarray, ndim: int) -> np.ndarray:
    """Reshape (B, 3) → (B, 1, …, 1, 3) so it broadcasts over the point axes of an ``ndim``-dim array."""
    origin = np.asarray(origin, np.float64)
    return origin.reshape(origin.shape[:-1] + (1,) * (ndim - origin.ndim) + (3,))


def local_to_global(points: np.ndarray, origin: np.ndarray) -> np.ndarray:
    """Agent-frame points (B, …, 2) to the global frame, float64; ``origin`` is (B, 3) x, y, yaw."""
    pts = np.asarray(points, np.float64)
    o = _broadcast(origin, pts.ndim)
    c, s = _rotation(o, inverse=True)
    x, y = pts[..., 0], pts[..., 1]
    return np.stack([c * x - s * y + o[..., 0], s * x + c * y + o[..., 1]], axis=-1)


def global_to_local(points: np.ndarray, origin: np.ndarray) -> np.ndarray:
    """Global points (B, …, 2) to each target's agent frame, float64 (inverse of :func:`local_to_global`)."""
    pts = np.asarray(points, np.float64)
    o = _broadcast(origin, pts.ndim)
    c, s = _rotation(o, inverse=False)
    x, y = pts[..., 0] - o[..., 0], pts[..., 1] - o[..., 1]
    return np.stack([c * x - s * y, s * x + c * y], axis=-1)


def drivable_union(polygons: list[shapely.Geometry]) -> shapely.Geometry:
    """One prepared (multi)polygon of all drivable-area polygons; see :func:`predzoo.geometry.polygon_union`."""
    return polygon_union(polygons)


class EvalMaps:
    """Per-map scoring geometry, loaded on first use and kept.

    The core class holds the geometry and computes what scoring needs from it; where a map's geometry
    comes from is a dataset plugin's: a subclass implements :meth:`_drivable_polygons` (and optionally
    :meth:`_canvas`, :meth:`_raster_polygons`, :meth:`_build_lane_graph`), as the nuScenes plugin's
    ``NuScenesEvalMaps`` does from the devkit's map files. :meth:`from_geometry` takes ready geometry
    (tests, or maps computed elsewhere).

    :param config: the scene config used to build lane graphs (pose spacing, node size).
    :param lane_graph: a function giving the lane graph of a map (e.g. ``adapter.lane_graph``), which
        takes precedence over :meth:`_build_lane_graph`.
    """

    def __init__(
        self, config: SceneConfig | None = None, lane_graph: Callable[[str], MapLaneGraph] | None = None
    ) -> None:
        self.config = config or SceneConfig()
        self._lane_graph_fn = lane_graph
        self._drivable: dict[str, shapely.Geometry] = {}
        self._rasters: dict[str, DrivableRaster] = {}
        self._graphs: dict[str, MapLaneGraph] = {}
        self._trees: dict[str, cKDTree] = {}
        self._lane_of_pose: dict[str, np.ndarray] = {}

    @classmethod
    def from_geometry(
        cls,
        drivable: Mapping[str, shapely.Geometry] | None = None,
        lane_graphs: Mapping[str, MapLaneGraph] | None = None,
    ) -> EvalMaps:
        """Scoring maps from given drivable areas and lane graphs; no file is read."""
        maps = cls()
        for name, geom in (drivable or {}).items():
            shapely.prepare(geom)
            maps._drivable[name] = geom
        maps._graphs.update(lane_graphs or {})
        return maps

    # -- where the geometry comes from: a dataset plugin's -------------------------------------------
    def _drivable_polygons(self, map_name: str) -> list[shapely.Geometry]:
        """Every drivable-area polygon of ``map_name`` (global frame)."""
        raise DatarootError(f"no geometry for map {map_name!r} and no dataroot to load it from")

    def _raster_polygons(self, map_name: str) -> list[shapely.Geometry]:
        """The polygons the off-road raster is drawn from (by default the drivable area's union)."""
        return [self.drivable_area(map_name)]

    def _canvas(self, map_name: str) -> tuple[float, float] | None:
        """The map's fixed raster canvas (width, height) in metres; None: just the drivable area's box."""
        return None

    def _build_lane_graph(self, map_name: str) -> MapLaneGraph:
        raise DatarootError(f"no lane graph for map {map_name!r} and no dataroot to build it from")

    # -- what scoring reads ------------------------------------------------------------------------------
    def drivable_area(self, map_name: str) -> shapely.Geometry:
        """The prepared union of ``map_name``'s drivable-area polygons (global frame)."""
        if map_name not in self._drivable:
            self._drivable[map_name] = drivable_union(self._drivable_polygons(map_name))
        return self._drivable[map_name]

    def drivable_raster(self, map_name: str) -> DrivableRaster:
        """The devkit's drivable-area mask of ``map_name`` (10 px/m over the map's canvas)."""
        if map_name not in self._rasters:
            self._rasters[map_name] = DrivableRaster.build(
                self._raster_polygons(map_name), self._canvas(map_name)
            )
        return self._rasters[map_name]

    def lane_graph(self, map_name: str) -> MapLaneGraph:
        """The lane graph of ``map_name`` (global lane poses, ``lane_of_node``, ``lane_tokens``)."""
        if map_name not in self._graphs:
            build = self._lane_graph_fn or self._build_lane_graph
            self._graphs[map_name] = build(map_name)
        return self._graphs[map_name]

    def pose_tree(self, map_name: str) -> cKDTree:
        """A KD-tree over the (x, y) of every lane pose of ``map_name``, row-aligned with ``poses``."""
        if map_name not in self._trees:
            self._trees[map_name] = cKDTree(self.lane_graph(map_name).poses[:, :2])
        return self._trees[map_name]

    def lane_of_pose(self, map_name: str) -> np.ndarray:
        """(P,) index into ``lane_tokens`` of each lane pose of ``map_name``."""
        if map_name not in self._lane_of_pose:
            graph = self.lane_graph(map_name)
            self._lane_of_pose[map_name] = np.repeat(graph.lane_of_node, np.diff(graph.offsets))
        return self._lane_of_pose[map_name]
