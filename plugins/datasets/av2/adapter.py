"""Argoverse 2 motion-forecasting scenarios as :class:`SceneSample` records, read through ``av2``.

A dataroot holds one folder per split (``train``, ``val``, and optionally ``train_val``, which SUMO-town
as AV2 writes), one folder per scenario in it, and in that
``scenario_<id>.parquet`` (read with ``load_argoverse_scenario_parquet``) beside
``log_map_archive_<id>.json`` (``ArgoverseStaticMap.from_json``). Each scenario gives one sample, its
focal track (the single-agent benchmark), at the last observed step (4.9 s, step 49 of 0…109).

What AV2 has and nuScenes has not, and back:

* Lanes: the centerline of each lane segment (``get_lane_segment_centerline``, 10 points midway between
  the boundaries) goes through :meth:`MapLaneGraph.from_centerlines`, so nodes are cut and spaced as for
  nuScenes; successor edges from ``successors``. A successor id that the scenario's map does not hold
  (AV2 maps are cropped around the scenario) has no node to point at: the edge is dropped and counted as
  the note ``missing_successor``.
* Proximal edges come from the same distance-and-heading rule as on nuScenes, not from AV2's
  ``left_neighbor_id``/``right_neighbor_id``: same-direction neighbours lie 3–4 m apart, so the rule finds
  them (and also lanes side by side that the map does not call neighbours, as nuScenes has none).
* Flags: on-crosswalk from ``vector_pedestrian_crossings``; AV2 maps have no stop lines, so the
  on-stop-line flag is 0 everywhere (the encoder sees a constant column).
* Agents: vehicles, buses, motorcyclists and cyclists are vehicles (the nuScenes ``vehicle.*`` prefix holds
  bicycles and motorcycles too), pedestrians set the pedestrian flag; static, background, construction,
  riderless-bicycle and unknown objects are left out (nuScenes' surrounding agents are movers too). Kept:
  tracks observed at the present step, inside the map extent.
* Motion states by ``PredictHelper``'s definitions (:func:`~predzoo.data.annotations.motion_states`) from
  positions and headings, each over one step of the configured frequency; AV2's own velocity column is
  not used, so the features mean what they mean on nuScenes.
"""

from __future__ import annotations

from collections import Counter
from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path
from typing import Any, ClassVar

import numpy as np

from predzoo.data.adapter import DatasetAdapter, SubmissionFormat
from predzoo.data.annotations import PEDESTRIAN, VEHICLE, motion_states
from predzoo.data.lane_graph import MapLaneGraph, centerline_poses
from predzoo.data.scene import AgentFrame, SkipSample, assemble_sample, history_features, inside_extent
from predzoo.errors import DatarootError
from predzoo.scene_config import SceneConfig
from predzoo.schema import SceneSample

#: AV2's grid: 10 Hz, 110 steps, the first 50 observed (``av2.datasets.motion_forecasting.constants``).
STEP_HZ, TOTAL_STEPS, OBSERVED_STEPS = 10, 110, 50
#: object types kept as agents, and their predzoo category.
AGENT_TYPES = {
    "vehicle": VEHICLE,
    "bus": VEHICLE,
    "motorcyclist": VEHICLE,
    "cyclist": VEHICLE,
    "pedestrian": PEDESTRIAN,
}
SPLIT_FOLDERS = {"train": "train", "train_val": "train", "val": "val"}


def require_av2() -> None:
    """One line, not a traceback, when the optional package is missing."""
    try:
        import av2  # noqa: F401
    except ImportError as exc:
        raise DatarootError(
            f"dataset 'av2' needs the av2 package ({exc}): pip install -c constraints.txt 'predzoo[av2]'"
        ) from None


def scenario_map_path(folder: Path) -> Path:
    """The one ``log_map_archive_*.json`` of a scenario folder; :class:`SkipSample` naming it otherwise."""
    found = sorted(folder.glob("log_map_archive_*.json"))
    if not found:
        raise SkipSample("no_map", f"{folder} holds no log_map_archive_*.json")
    return found[0]


def load_static_map(folder: Path) -> Any:
    from av2.map.map_api import ArgoverseStaticMap

    path = scenario_map_path(folder)
    try:
        return ArgoverseStaticMap.from_json(path)
    except (KeyError, ValueError, TypeError) as exc:
        raise SkipSample("bad_map", f"{path}: {type(exc).__name__}: {exc}") from None


def lanes_near(segments: dict[int, Any], centre: np.ndarray, radius: float) -> list[int]:
    """Ids of the lane segments whose boundaries' bounding box comes within ``radius`` of ``centre``.

    A centerline lies inside its boundaries' bounding box, so a lane left out has no pose within
    ``radius``: with the extent's circumscribed radius, the cropped graph is the same as from all lanes.
    """
    ids = sorted(segments)
    if not ids:
        return []
    boxes = np.array(
        [
            np.r_[
                np.minimum(
                    segments[i].left_lane_boundary.xyz[:, :2].min(0),
                    segments[i].right_lane_boundary.xyz[:, :2].min(0),
                ),
                np.maximum(
                    segments[i].left_lane_boundary.xyz[:, :2].max(0),
                    segments[i].right_lane_boundary.xyz[:, :2].max(0),
                ),
            ]
            for i in ids
        ]
    )
    gap = np.maximum(np.maximum(boxes[:, :2] - centre, centre - boxes[:, 2:]), 0.0)
    return [i for i, d in zip(ids, np.linalg.norm(gap, axis=1), strict=True) if d <= radius]


def lane_graph_of(
    static_map: Any, map_name: str, config: SceneConfig, centre: np.ndarray | None = None
) -> tuple[MapLaneGraph, list[str]]:
    """The lane graph of an AV2 map, and the ``lane -> successor`` pairs whose successor the map lacks.

    With ``centre`` (the target's position), only lanes that can reach into its extent are turned into
    nodes (:func:`lanes_near`): the same sample, without resampling a whole city block of lanes.
    """
    import shapely

    segments = static_map.vector_lane_segments
    ids = sorted(segments)
    missing = [f"{i} -> {s}" for i in ids for s in segments[i].successors if s not in segments]
    if centre is not None:
        ids = lanes_near(segments, np.asarray(centre, np.float64), config.extent_radius)
    lanes = {str(i): centerline_poses(static_map.get_lane_segment_centerline(i)) for i in ids}
    successors = {str(i): [str(s) for s in segments[i].successors] for i in ids}
    crosswalks = [
        shapely.Polygon(pc.polygon[:, :2]) for pc in static_map.get_scenario_ped_crossings()
    ]  # AV2 maps have no stop lines
    graph = MapLaneGraph.from_centerlines(map_name, lanes, successors, [], crosswalks, config)
    return graph, missing


@dataclass(frozen=True)
class AV2Config:
    """Options of the AV2 adapter (the scene config is separate: :meth:`AV2Adapter.default_scene`)."""

    #: ``train_val`` (model selection) is every N-th scenario of ``train`` by sorted id, the first one
    #: included; ``train`` is the rest, so the two never share a scenario.
    holdout_every: int = 20


class AV2Adapter(DatasetAdapter):
    """Scenarios of an Argoverse 2 motion-forecasting dataroot, one focal-track sample each."""

    name = "av2"
    Config = AV2Config
    splits: ClassVar[tuple[str, ...]] = tuple(SPLIT_FOLDERS)
    table_metrics: ClassVar[tuple[str, ...] | None] = (
        "minADE_1",
        "minFDE_1",
        "minADE_6",
        "minFDE_6",
        "MissRate_2_6",
        "brier-minFDE_6",
        "minADE_10",
        "OffRoadRate",
    )

    def __init__(self, dataroot: str | Path, config: Any = None, scene: SceneConfig | None = None) -> None:
        require_av2()
        super().__init__(dataroot, config, scene)
        if not self.dataroot.is_dir():
            raise DatarootError(f"dataroot {self.dataroot} does not exist")
        stride = STEP_HZ / self.scene.frequency_hz
        if abs(stride - round(stride)) > 1e-9 or stride < 1:
            raise DatarootError(
                f"AV2 is recorded at {STEP_HZ} Hz: frequency_hz must divide it, got {self.scene.frequency_hz}"
            )
        self.stride = round(stride)
        present = OBSERVED_STEPS - 1
        self.hist_steps = present - self.stride * np.arange(self.scene.past_steps - 1, -1, -1)
        self.future_steps = present + self.stride * np.arange(1, self.scene.future_steps + 1)
        if self.hist_steps[0] < 0 or self.future_steps[-1] >= TOTAL_STEPS:
            raise DatarootError(
                f"the scene config asks for steps {self.hist_steps[0]}…{self.future_steps[-1]}; "
                f"an AV2 scenario holds 0…{TOTAL_STEPS - 1} ({OBSERVED_STEPS} observed)"
            )

    @classmethod
    def default_scene(cls) -> SceneConfig:
        """AV2's benchmark setting: 10 Hz, the 50 observed steps (4.9 s before now), 60 future points.

        ``traversal_densify`` 2 keeps the traversal's point spacing of nuScenes (20 points a second).
        """
        return SceneConfig(past_seconds=4.9, future_seconds=6.0, frequency_hz=10.0, traversal_densify=2)

    @classmethod
    def synthesize_sumo_town(
        cls, out: str | Path, preset: str, seed: int, progress: Callable[[str, float], None] | None = None
    ) -> Path:
        """SUMO-town as AV2 scenarios and maps (:mod:`predzoo_plugins.datasets.av2.writer`)."""
        from predzoo_plugins.datasets.av2.writer import synthesize_av2

        return synthesize_av2(out, preset, seed, progress)

    @classmethod
    def recognizes(cls, dataroot: str | Path) -> bool:
        root = Path(dataroot)
        return any(next(root.glob(f"{f}/*/scenario_*.parquet"), None) for f in ("train", "val", "test"))

    def eval_maps(self) -> Any:
        """Off-road and lane metrics against each scenario's own map (drivable areas, lanes)."""
        from predzoo_plugins.datasets.av2.evaluation import AV2EvalMaps

        return AV2EvalMaps(self.dataroot, self.scene, ("train", "train_val", "val"))

    def benchmark_metrics(self) -> Any:
        """minADE/minFDE/MissRate_2/brier-minFDE at K = 1 and 6, by ``av2``'s own functions."""
        from predzoo_plugins.datasets.av2.evaluation import AV2Metrics

        return AV2Metrics()

    @classmethod
    def submission_format(cls) -> SubmissionFormat:
        """The challenge parquet of ``ChallengeSubmission`` (:mod:`.submission`): each focal track's top 6
        modes in the city frame."""
        require_av2()
        from predzoo_plugins.datasets.av2.submission import write_av2_submission

        return SubmissionFormat(
            ".parquet", "the AV2 challenge parquet (ChallengeSubmission)", write_av2_submission
        )

    # -- splits ----------------------------------------------------------------------------------------
    def split_tokens(self, split: str) -> list[str]:
        """``folder/scenario_id`` of every scenario of ``split``, sorted; an empty split is an error.

        A dataroot with a ``train_val`` folder (SUMO-town as AV2) holds its model-selection split there;
        otherwise ``train_val`` is every ``holdout_every``-th ``train`` scenario and ``train`` the rest.
        """
        if split not in SPLIT_FOLDERS:
            raise DatarootError(f"unknown AV2 split {split!r}; choose one of {', '.join(SPLIT_FOLDERS)}")
        folder = SPLIT_FOLDERS[split]
        own_holdout = (self.dataroot / "train_val").is_dir()  # SUMO-town as AV2 writes its own
        if own_holdout and split == "train_val":
            folder = "train_val"
        root = self.dataroot / folder
        ids = sorted(d.name for d in root.iterdir() if d.is_dir()) if root.is_dir() else []
        if split != "val" and not own_holdout:
            every = self.config.holdout_every
            ids = [s for k, s in enumerate(ids) if (k % every == 0) == (split == "train_val")]
        if not ids:
            raise DatarootError(f"AV2 split {split!r} is empty: no scenario folder under {root}")
        return [f"{folder}/{s}" for s in ids]

    # -- one sample ------------------------------------------------------------------------------------
    def build(self, token: str) -> tuple[SceneSample, Counter]:
        """The focal track's sample of scenario ``folder/id``; :class:`SkipSample` names what is wrong."""
        from av2.datasets.motion_forecasting.scenario_serialization import load_argoverse_scenario_parquet

        cfg = self.scene
        folder = self.dataroot / token
        sid = folder.name
        parquet = folder / f"scenario_{sid}.parquet"
        if not parquet.is_file():
            raise SkipSample("no_scenario", f"{folder} holds no scenario_{sid}.parquet")
        static_map = load_static_map(folder)
        try:
            scenario = load_argoverse_scenario_parquet(parquet)
        except ValueError as exc:
            reason = "unknown_object_type" if "ObjectType" in str(exc) else "bad_scenario"
            raise SkipSample(reason, f"scenario {sid}: {exc}") from None

        tracks = {t.track_id: t for t in scenario.tracks}
        focal = tracks.get(scenario.focal_track_id)
        if focal is None:
            raise SkipSample(
                "no_focal_track",
                f"scenario {sid}: focal track {scenario.focal_track_id!r} is not among its {len(tracks)} tracks",
            )
        steps = {s.timestep for s in focal.object_states}
        need = {*self.hist_steps[-1:].tolist(), *self.future_steps.tolist()}
        if not need <= steps:
            raise SkipSample(
                "short_focal_track",
                f"scenario {sid}: focal track {focal.track_id!r} has {len(steps)} of {TOTAL_STEPS} steps "
                f"({len(steps) / STEP_HZ:.1f} s of {TOTAL_STEPS / STEP_HZ:.0f} s)",
            )

        # every kept state in one flat array, tracks one after another (the focal track first)
        kept = [focal] + [t for t in scenario.tracks if t is not focal and t.object_type.value in AGENT_TYPES]
        states = [sorted(t.object_states, key=lambda s: s.timestep) for t in kept]
        counts = np.array([len(s) for s in states])
        flat = [s for track in states for s in track]
        xy = np.array([s.position for s in flat], np.float64).reshape(-1, 2)
        yaw = np.array([s.heading for s in flat], np.float64)
        step = np.array([s.timestep for s in flat], np.int64)
        track_of = np.repeat(np.arange(len(kept)), counts)
        grid = np.full((len(kept), TOTAL_STEPS), -1, np.int64)
        grid[track_of, step] = np.arange(len(flat))
        prev_step = step - self.stride
        prev = np.where(prev_step >= 0, grid[track_of, np.maximum(prev_step, 0)], -1)
        speed, accel, yaw_rate, gap = motion_states(xy, yaw, step / STEP_HZ, prev, cfg.max_time_diff)
        category = np.array([AGENT_TYPES.get(t.object_type.value, VEHICLE) for t in kept])[track_of]

        present = int(self.hist_steps[-1])
        now = grid[0, present]
        frame = AgentFrame(xy[now], float(yaw[now]))
        future = frame.to_local(xy[grid[0, self.future_steps]])
        others = np.flatnonzero(grid[1:, present] >= 0) + 1
        others = others[inside_extent(frame.to_local(xy[grid[others, present]]), cfg.extent)]
        hist_rows = grid[np.concatenate([[0], others])][:, self.hist_steps]
        feats, valid, notes = history_features(hist_rows, frame, xy, (speed, accel, yaw_rate), category, gap)
        graph, missing = lane_graph_of(static_map, sid, cfg, centre=xy[now])
        if missing:
            notes["missing_successor"] += len(missing)
        sample = assemble_sample(
            instance_token=str(focal.track_id),
            sample_token=sid,
            map_name=sid,
            frame=frame,
            graph=graph,
            future=future,
            feats=feats,
            valid=valid,
            cfg=cfg,
            notes=notes,
        )
        return sample, notes
