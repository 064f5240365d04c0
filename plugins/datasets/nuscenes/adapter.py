"""Read a nuScenes-format dataroot through the devkit and build one :class:`SceneSample` per target.

The devkit does the reading: ``NuScenes`` loads the tables, ``get_prediction_challenge_split`` names
the targets, ``NuScenesMap`` gives the lanes. What is expensive is done once: the lane graph per map
(:class:`MapLaneGraph`) and the poses, links and motion states of every annotation
(:class:`AnnotationIndex`, which follows ``PredictHelper``'s definitions and is tested against it). A
sample then only crops and transforms arrays, and the devkit's tables — gigabytes for a nuScenes-sized
dataroot — can be released before worker processes fork (:meth:`NuScenesAdapter.release_tables`).
"""

from __future__ import annotations

import contextlib
import gc
import io
import json
from collections import Counter
from collections.abc import Callable, Sequence
from pathlib import Path
from typing import TYPE_CHECKING, Any, ClassVar

import numpy as np
from predzoo_plugins.datasets.nuscenes.annotations import AnnotationIndex
from predzoo_plugins.datasets.nuscenes.lane_graph import lane_graph_of

from predzoo.data.adapter import DatasetAdapter, SubmissionFormat
from predzoo.data.lane_graph import MapLaneGraph
from predzoo.data.scene import AgentFrame, SkipSample, assemble_sample, history_features, inside_extent
from predzoo.errors import DatarootError
from predzoo.scene_config import SceneConfig
from predzoo.schema import SceneSample

if TYPE_CHECKING:  # the devkit is imported where it is used, so listing the plugin stays light
    from nuscenes.nuscenes import NuScenes
    from nuscenes.prediction import PredictHelper
    from predzoo_plugins.datasets.nuscenes.evaluation import NuScenesEvalMaps

__all__ = ["SPLITS", "NuScenesAdapter", "SkipSample", "check_dataroot"]

SPLITS = ("mini_train", "mini_val", "train", "train_val", "val")
#: the 13 tables ``NuScenes(...)`` loads from ``<dataroot>/<version>/`` (the writer in
#: :mod:`predzoo.synth.nuscenes_format` writes the same list; a test holds them equal)
TABLES = (
    "category",
    "attribute",
    "visibility",
    "instance",
    "sensor",
    "calibrated_sensor",
    "ego_pose",
    "log",
    "scene",
    "sample",
    "sample_data",
    "sample_annotation",
    "map",
)
#: the table version SUMO-town writes and a full nuScenes download holds
DEFAULT_VERSION = "v1.0-trainval"


def check_dataroot(dataroot: str | Path, version: str) -> Path:
    """Raise :class:`DatarootError` naming the first missing folder or table."""
    root = Path(dataroot)
    if not root.is_dir():
        raise DatarootError(f"dataroot {root} does not exist (pass --dataroot, or omit it for SUMO-town)")
    tables = root / version
    if not tables.is_dir():
        found = sorted(p.name for p in root.iterdir() if p.is_dir() and p.name.startswith("v"))
        raise DatarootError(f"no version folder {tables}; versions here: {', '.join(found) or 'none'}")
    missing = [t for t in TABLES if not (tables / f"{t}.json").is_file()]
    if missing:
        raise DatarootError(f"{tables} lacks table(s): {', '.join(f'{t}.json' for t in missing)}")
    return root


class NuScenesAdapter(DatasetAdapter):
    """Samples from one dataroot/version; the devkit's tables, the annotation index and the lane graphs
    are loaded on first use and kept (so opening an adapter only for its scoring maps reads no table)."""

    name: ClassVar[str] = "nuscenes"
    splits: ClassVar[tuple[str, ...]] = SPLITS

    def __init__(
        self,
        dataroot: str | Path,
        version: str = DEFAULT_VERSION,
        scene: SceneConfig | None = None,
        config: Any = None,
    ) -> None:
        super().__init__(check_dataroot(dataroot, version), config, scene, version)
        self._nusc: NuScenes | None = None
        self._helper: PredictHelper | None = None
        self._index: AnnotationIndex | None = None
        self._graphs: dict[str, MapLaneGraph] = {}

    @classmethod
    def open(
        cls, dataroot: str | Path, *, version: str = "", scene: SceneConfig | None = None, config: Any = None
    ) -> NuScenesAdapter:
        return cls(dataroot, version or DEFAULT_VERSION, scene, config)

    @classmethod
    def key_tag(cls) -> str | None:
        """None: nuScenes' caches, data sources and runs keep the keys they had before datasets were plugins."""
        return None

    @classmethod
    def recognizes(cls, dataroot: str | Path) -> bool:
        return (Path(dataroot) / "maps" / "prediction" / "prediction_scenes.json").is_file()

    @classmethod
    def synthesize_sumo_town(
        cls, out: str | Path, preset: str, seed: int, progress: Callable[[str, float], None] | None = None
    ) -> Path:
        """SUMO-town in the devkit's format (:func:`predzoo.synth.sumo_town.synthesize`)."""
        from predzoo.synth.sumo_town import synthesize

        return Path(synthesize(out, preset=preset, seed=seed, progress=progress))

    @classmethod
    def submission_format(cls) -> SubmissionFormat:
        from predzoo_plugins.datasets.nuscenes.submission import NUSCENES_SUBMISSION

        return NUSCENES_SUBMISSION

    def eval_maps(self) -> NuScenesEvalMaps:
        """The drivable area and lane graphs of the dataroot's map files, as the devkit's metrics read them."""
        from predzoo_plugins.datasets.nuscenes.evaluation import NuScenesEvalMaps

        return NuScenesEvalMaps(self.dataroot, self.scene)

    # -- the devkit's tables, loaded on first use ------------------------------------------------------
    @property
    def nusc(self) -> NuScenes:
        """The devkit's ``NuScenes`` (loaded again if :meth:`release_tables` dropped it)."""
        if self._nusc is None:
            from nuscenes.nuscenes import NuScenes

            try:
                with contextlib.redirect_stdout(io.StringIO()):
                    self._nusc = NuScenes(version=self.version, dataroot=str(self.dataroot), verbose=False)
            except (KeyError, json.JSONDecodeError, AssertionError) as exc:
                raise DatarootError(
                    f"the devkit could not load {self.dataroot / self.version}: {exc!r}"
                ) from exc
        return self._nusc

    @property
    def helper(self) -> PredictHelper:
        if self._helper is None:
            from nuscenes.prediction import PredictHelper

            self._helper = PredictHelper(self.nusc)
        return self._helper

    @property
    def index(self) -> AnnotationIndex:
        """Poses, links and motion states of every annotation (all that :meth:`build` needs)."""
        if self._index is None:
            cfg = self.scene
            self._index = AnnotationIndex.build(
                self.nusc, cfg.max_time_diff, cfg.vehicle_prefix, cfg.pedestrian_prefix
            )
        return self._index

    # -- lookups -------------------------------------------------------------------------------------
    def split_tokens(self, split: str) -> list[str]:
        """The ``instance_sample`` tokens of a prediction-challenge split (devkit)."""
        if split not in SPLITS:
            raise DatarootError(f"unknown split {split!r}; choose one of {', '.join(SPLITS)}")
        path = self.dataroot / "maps" / "prediction" / "prediction_scenes.json"
        if not path.is_file():
            raise DatarootError(f"{path} is missing: the devkit reads the challenge splits from it")
        from nuscenes.eval.prediction.splits import get_prediction_challenge_split

        return get_prediction_challenge_split(split, dataroot=str(self.dataroot))

    def lane_graph(self, map_name: str) -> MapLaneGraph:
        """The lane graph of ``map_name``, built on first use."""
        if map_name not in self._graphs:
            path = self.dataroot / "maps" / "expansion" / f"{map_name}.json"
            if not path.is_file():
                raise DatarootError(f"map expansion file {path} is missing (map {map_name!r})")
            from nuscenes.map_expansion.map_api import NuScenesMap

            nusc_map = NuScenesMap(dataroot=str(self.dataroot), map_name=map_name)
            self._graphs[map_name] = lane_graph_of(nusc_map, self.scene)
        return self._graphs[map_name]

    def maps_of(self, tokens: list[str]) -> list[str]:
        """The distinct maps the tokens' samples lie on, sorted."""
        found = {self.index.map_of_sample(t.rpartition("_")[2]) for t in tokens}
        return sorted(m for m in found if m)

    def scene_of(self, tokens: Sequence[str]) -> list[str]:
        """The scene token of each ``instance_sample`` token, from the ``sample`` table (read as JSON, so
        scoring does not load the devkit's every table for it)."""
        path = self.dataroot / self.version / "sample.json"
        try:
            scene = {row["token"]: row["scene_token"] for row in json.loads(path.read_text())}
        except (OSError, ValueError, KeyError, TypeError) as exc:
            raise DatarootError(f"{path}: cannot read the samples' scenes ({exc})") from exc
        missing = [t for t in tokens if t.rpartition("_")[2] not in scene]
        if missing:
            raise DatarootError(f"{path} has no sample for {len(missing)} target(s), e.g. {missing[0]!r}")
        return [scene[t.rpartition("_")[2]] for t in tokens]

    def preload(self, tokens: list[str]) -> None:
        """Build the lane graphs of the maps ``tokens`` lie on (before workers fork, so they share them)."""
        for map_name in self.maps_of(tokens):
            self.lane_graph(map_name)

    def release_tables(self) -> None:
        """Drop the devkit's tables (the index holds all that samples need) to free their memory."""
        self.index  # noqa: B018 -- built first: it is what samples read
        self._nusc = None
        self._helper = None
        gc.collect()

    # -- one sample ----------------------------------------------------------------------------------
    def build(self, token: str) -> tuple[SceneSample, Counter]:
        """The sample for ``instance_sample`` token, and notes to count (see :func:`~predzoo.data.scene.history_features`).

        Raises :class:`SkipSample` for a target that cannot be used (no annotation, a non-finite present
        pose, a short or non-finite future, no lane node within the extent).
        """
        cfg, idx = self.scene, self.index
        try:
            instance, sample = token.split("_")
        except ValueError as exc:
            raise SkipSample("bad_token", token) from exc
        row = idx.row_of(instance, sample)
        if row is None:
            raise SkipSample("no_annotation", token)

        if not (np.isfinite(idx.xy[row]).all() and np.isfinite(idx.yaw[row])):
            raise SkipSample("non_finite_pose", "its present pose in sample_annotation is not finite")
        frame = AgentFrame(idx.xy[row], float(idx.yaw[row]))
        future = frame.to_local(idx.xy[idx.future_rows(row, cfg.future_seconds, cfg.frequency_hz)])
        if future.shape[0] < cfg.future_steps:
            raise SkipSample("short_future", f"{future.shape[0]} of {cfg.future_steps} points")
        future = future[: cfg.future_steps]
        if not np.isfinite(future).all():
            raise SkipSample("nan_future", token)

        # target and surrounding agents share one vectorised path
        rows = idx.rows_of_sample(sample)
        rows = rows[(rows != row) & (idx.category[rows] != 0)]
        rows = rows[inside_extent(frame.to_local(idx.xy[rows]), cfg.extent)]
        hist_rows = idx.history_rows(np.concatenate([[row], rows]), cfg.past_steps, cfg.frequency_hz)
        motion = (idx.speed, idx.accel, idx.yaw_rate)
        feats, valid, notes = history_features(hist_rows, frame, idx.xy, motion, idx.category, idx.motion_gap)
        map_name = idx.map_of_sample(sample)
        sample_rec = assemble_sample(
            instance_token=instance,
            sample_token=sample,
            map_name=map_name,
            frame=frame,
            graph=self.lane_graph(map_name),
            future=future,
            feats=feats,
            valid=valid,
            cfg=cfg,
            notes=notes,
        )
        return sample_rec, notes
