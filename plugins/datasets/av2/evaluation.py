"""Scoring on Argoverse 2: the benchmark's metrics through ``av2``'s own functions, and the geometry
predzoo's off-road rate and lane metrics need, from each scenario's map.

The AV2 benchmark (single agent) scores up to 6 modes: minADE_6, minFDE_6, MissRate_2_6 (a miss: the
final point of *every* mode more than 2 m from the truth — unlike nuScenes' largest pointwise distance)
and brier-minFDE_6 (minFDE plus (1 − p)² of the mode with the least FDE, p normalised over the 6), and
the same at K = 1. predzoo's decoders give K = 10 modes most likely first, so the top 6 (and the top 1)
are scored, their probabilities renormalised, as a challenge submission of those modes would be.
"""

from __future__ import annotations

from collections.abc import Sequence
from pathlib import Path

import numpy as np
import shapely

from predzoo.data.lane_graph import MapLaneGraph
from predzoo.errors import DatarootError
from predzoo.evaluation.maps import EvalMaps, drivable_union
from predzoo.evaluation.raster import DrivableRaster
from predzoo.scene_config import SceneConfig

#: the K the AV2 leaderboard reports, and its miss threshold (metres)
AV2_KS = (1, 6)
MISS_THRESHOLD_M = 2.0


class AV2Metrics:
    """Mean AV2 benchmark metrics over batches, each computed per target by ``av2``'s functions."""

    def __init__(self, ks: Sequence[int] = AV2_KS) -> None:
        self.ks = tuple(ks)
        self.rows: list[dict[str, float]] = []

    def update(self, prediction: object, batch: object) -> None:
        traj = prediction.traj.detach().cpu().double().numpy()  # type: ignore[attr-defined]
        probs = prediction.probs.detach().cpu().double().numpy()  # type: ignore[attr-defined]
        future = batch.target_future.detach().cpu().double().numpy()  # type: ignore[attr-defined]
        for b in range(traj.shape[0]):
            self.rows.append(av2_scores(traj[b], probs[b], future[b], self.ks))

    def compute(self) -> dict[str, float]:
        if not self.rows:
            return {}
        return {k: float(np.mean([r[k] for r in self.rows])) for k in self.rows[0]}


def av2_scores(
    traj: np.ndarray, probs: np.ndarray, future: np.ndarray, ks: Sequence[int] = AV2_KS
) -> dict[str, float]:
    """One target's AV2 metrics from its modes ``(K, F, 2)`` (most likely first), ``probs`` ``(K,)`` and
    the truth ``(F, 2)``: ``minADE_k``, ``minFDE_k``, ``MissRate_2_k``, ``brier-minFDE_k`` for each k."""
    from av2.datasets.motion_forecasting.eval import metrics as m

    out: dict[str, float] = {}
    for k in ks:
        top, p = traj[:k], np.clip(probs[:k], 0.0, None)
        p = p / p.sum() if p.sum() > 0 else np.full(len(top), 1.0 / len(top))
        fde = m.compute_fde(top, future)
        best = int(np.argmin(fde))
        out[f"minADE_{k}"] = float(m.compute_ade(top, future).min())
        out[f"minFDE_{k}"] = float(fde[best])
        out[f"MissRate_2_{k}"] = float(m.compute_is_missed_prediction(top, future, MISS_THRESHOLD_M).all())
        out[f"brier-minFDE_{k}"] = float(m.compute_brier_fde(top, future, p, normalize=True)[best])
    return out


class AV2EvalMaps(EvalMaps):
    """:class:`EvalMaps` whose maps are scenarios' ``log_map_archive_*.json`` (map name = scenario id).

    The drivable area is the union of the map's ``vector_drivable_areas``; its off-road raster has no
    fixed canvas (AV2 maps are local), the devkit's rule otherwise: 10 px/m, a spline through each mode.
    """

    def __init__(self, dataroot: str | Path, config: SceneConfig, folders: Sequence[str]) -> None:
        super().__init__(config)
        self.av2_root = Path(dataroot)
        self.folders = tuple(folders)

    def _folder(self, map_name: str) -> Path:
        for folder in self.folders:
            path = self.av2_root / folder / map_name
            if path.is_dir():
                return path
        raise DatarootError(f"no scenario folder {map_name} under {self.av2_root}")

    def _static_map(self, map_name: str) -> object:
        from predzoo_plugins.datasets.av2.adapter import load_static_map

        return load_static_map(self._folder(map_name))

    def drivable_area(self, map_name: str) -> shapely.Geometry:
        if map_name not in self._drivable:
            areas = self._static_map(map_name).get_scenario_vector_drivable_areas()  # type: ignore[attr-defined]
            self._drivable[map_name] = drivable_union([shapely.Polygon(a.xyz[:, :2]) for a in areas])
        return self._drivable[map_name]

    def drivable_raster(self, map_name: str) -> DrivableRaster:
        if map_name not in self._rasters:
            self._rasters[map_name] = DrivableRaster.build([self.drivable_area(map_name)], None)
        return self._rasters[map_name]

    def lane_graph(self, map_name: str) -> MapLaneGraph:
        if map_name not in self._graphs:
            from predzoo_plugins.datasets.av2.adapter import lane_graph_of

            self._graphs[map_name] = lane_graph_of(self._static_map(map_name), map_name, self.config)[0]
        return self._graphs[map_name]
