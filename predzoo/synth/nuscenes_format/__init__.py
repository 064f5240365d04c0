"""Write a nuScenes-format dataroot from plain geometry and tracks.

Both the test fixture (:mod:`predzoo.synth.fixture`) and the SUMO-town default dataset produce their data
as the records below and hand them to :func:`write_dataroot`, so everything downstream reads them through
the official nuscenes-devkit exactly as it reads real nuScenes.

Coordinates are global metres of the map named by ``MapLayers.name``; yaw is radians, counter-clockwise
from +x. Agent poses are box centres.

What is written (``<dataroot>`` below), and the devkit reader each part was checked against:

- ``<version>/*.json``: the 13 tables ``NuScenes.__init__`` loads. Every scene gets its own log (location =
  map name). The ego track is stored the way real nuScenes stores it: one ``LIDAR_TOP`` key-frame
  ``sample_data`` per sample pointing at an ``ego_pose`` (the point-cloud files themselves are not
  written, so only pose look-ups work, not ``get_sample_data``). Visibility tokens are the real ones
  (``"1"`` … ``"4"``, all annotations ``"4"``); every other token is :func:`make_token` (an md5 hex digest).
- ``maps/<hash>.png``: the ``semantic_prior`` basemap of each map record (the real file name per location),
  drivable area white on black at the devkit's fixed 0.1 m/pixel, covering ``[0, max x] × [0, max y]`` of
  the map's geometry plus a margin, so ``MapMask`` look-ups are georeferenced.
- ``maps/expansion/<map>.json``: map version 1.3 for ``NuScenesMap``; lanes and connectors with polygons,
  edge lines, divider segments, ``arcline_path_3`` (one straight piece per centreline segment) and
  ``connectivity``; drivable areas, crossings, walkways and stop lines; the other layers empty. The
  locations not given get an empty map, because the devkit's ``load_all_maps`` (used by its
  ``OffRoadRate`` metric and ``StaticLayerRasterizer``) opens all four.
- ``maps/prediction/prediction_scenes.json``: ``{scene name: ["<instance>_<sample>", ...]}`` for
  ``nuscenes.eval.prediction.splits.get_prediction_challenge_split``.

The records and tokens live in :mod:`~predzoo.synth.nuscenes_format.records`, the map expansion JSON
and basemap in :mod:`~predzoo.synth.nuscenes_format.map_json`, the tables and the writer in
:mod:`~predzoo.synth.nuscenes_format.tables`; importers use this package.
"""

from predzoo.synth.nuscenes_format.records import (
    ATTRIBUTES,
    BASEMAP_MARGIN,
    BASEMAP_RESOLUTION,
    CATEGORIES,
    MAP_HASHES,
    MAP_SIZES,
    MIN_SEGMENT,
    MOVING_SPEED,
    POSITION_DECIMALS,
    ROTATION_DECIMALS,
    STOP_LINE_CUE_DISTANCE,
    STOP_LINE_TYPES,
    STRAIGHT_RADIUS,
    VISIBILITIES,
    AgentTrack,
    LaneRecord,
    MapLayers,
    SceneRecord,
    StopLineRecord,
    annotation_token,
    attribute_token,
    category_token,
    instance_token,
    lane_token,
    layer_token,
    make_token,
    sample_token,
    scene_token,
)
from predzoo.synth.nuscenes_format.tables import (
    TABLES,
    challenge_scene_names,
    default_prediction_targets,
    write_dataroot,
)

__all__ = [
    "ATTRIBUTES",
    "BASEMAP_MARGIN",
    "BASEMAP_RESOLUTION",
    "CATEGORIES",
    "MAP_HASHES",
    "MAP_SIZES",
    "MIN_SEGMENT",
    "MOVING_SPEED",
    "POSITION_DECIMALS",
    "ROTATION_DECIMALS",
    "STOP_LINE_CUE_DISTANCE",
    "STOP_LINE_TYPES",
    "STRAIGHT_RADIUS",
    "TABLES",
    "VISIBILITIES",
    "AgentTrack",
    "LaneRecord",
    "MapLayers",
    "SceneRecord",
    "StopLineRecord",
    "annotation_token",
    "attribute_token",
    "category_token",
    "challenge_scene_names",
    "default_prediction_targets",
    "instance_token",
    "lane_token",
    "layer_token",
    "make_token",
    "sample_token",
    "scene_token",
    "write_dataroot",
]
