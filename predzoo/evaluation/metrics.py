"""nuScenes leaderboard metrics and the PGP paper's diversity metrics, vectorised over a batch.

Every function works on whole batches (numpy, float64; torch tensors are accepted and copied to the
CPU): no Python loop over samples, modes or points. Definitions (B samples, K modes, F = 12 points):

**Displacement** — identical to ``nuscenes.eval.prediction.metrics`` (tested against it to 1e-6):

- Modes are ranked by probability, most likely first, and equal probabilities keep the order in which
  the prediction lists them (a stable sort). predzoo's decoders already list their modes in a total
  order (:mod:`predzoo.model.sampling_decoder`: cluster size, then spread, then index), so the ranking is the
  decoder's. The devkit ranks with ``np.flip(np.argsort(probs))``, which reverses ties even where
  numpy's argsort is stable and leaves them to the machine's sorting kernel where it is not (AVX-512);
  so the submission writes strictly decreasing probabilities
  (:func:`devkit_probabilities`, a few ULPs at most) and the devkit
  sees this same order.
- ``minADE_k``: the smallest mean pointwise L2 distance to the ground truth among the top-k modes;
  ``minFDE_k``: the same for the final point.
- ``MissRate_2_k``: 1 when *every* one of the top-k modes has a largest pointwise distance ``>= 2 m``
  (the devkit's ``miss_max_distances`` uses ``>=``: a mode exactly 2 m away is a miss), else 0.
- When k exceeds the number of modes K, k is clamped to K (the devkit's ``desired_number_of_modes``):
  ``minADE_10`` of a 5-mode prediction is its ``minADE_5``.
- Each is averaged over samples (the devkit's ``RowMean``).
- A point with a non-finite predicted coordinate (NaN, ±inf) is infinitely far from the ground truth:
  a mode holding one misses and its ADE and FDE are ``inf``, so it is never the best mode while any
  other is finite, and a sample whose top-k modes are all non-finite has ``minADE_k = inf`` (and so
  does the mean). NaN compares as False, so without this rule a decoder that returns NaN would never
  miss. Finite predictions score exactly as before.

**OffRoadRate** — as the devkit's ``OffRoadRate`` computes it (tested against that class to 1e-6): the
fraction of a sample's modes (all of them, up to the 25 a submission holds) that are not entirely on the
drivable area, averaged over samples. Modes go to the global frame with ``origin`` (float64, the very
arrays the submission writes); each mode's unique points get FITPACK's smoothing cubic spline
(``s = 0.1``) evaluated at 200 points (≤ 3 unique points: those points), and a mode is off-road when any
point lands outside the map's fixed canvas or on a 0 pixel of the drivable-area mask at 10 px/m.
:mod:`predzoo.evaluation.raster` builds that mask once per map, only over the window that holds the
drivable area and bit-packed (the devkit rasterises all four full maps, ~3 GB). So a corner cut between
two on-road points is off-road, and the boundary is quantised to 0.1 m pixels. A mode with a non-finite
point is off-road (it is not on the drivable area), and its final point reaches no lane for ``lanes_10``.

``OffRoadRatePolygon`` (optional, ``polygon_offroad=True``) is predzoo's earlier, exact-geometry test: the
F predicted points themselves (optionally ``offroad_substeps`` linear sub-points per step) against the
prepared union of the ``drivable_area`` polygons with ``shapely.contains_xy`` (a point on the boundary
is off-road), over the top-10 modes. It is not the paper's figure.

**Diversity over the top-10 modes** (paper §5, Tables 4–5), averaged over samples. The paper defines
them in words only: "To measure lateral diversity, we report the average number of distinct final lanes
reached, and the variance of final heading angle of the target vehicle (σ²yaw) for the set of K
trajectories. To measure longitudinal diversity, we report the variance of average speeds (σ²speed) and
accelerations (σ²acc) for the set of K trajectories." The readings of those words below are predzoo's;
the reference implementation has no diversity metrics to follow. Each mode's
kinematics come from its F points at 2 Hz (Δt = 0.5 s) with the target's present position (0, 0)
prepended, so there are F steps ``d_t = p_t − p_{t−1}``:

- speed ``s_t = |d_t| / Δt`` (m/s); average speed = mean of the F step speeds;
- acceleration ``a_t = (s_t − s_{t−1}) / Δt`` for t = 2 … F (signed, along the path, m/s²); average
  acceleration = their mean, ``(s_F − s_1) / ((F − 1) Δt)``: braking modes are negative;
- final heading = direction of the mode's last movement of at least ``heading_dist`` (1 m): from the
  latest earlier point (the present position included) that lies ``heading_dist`` or more from the final
  point, to the final point. A step-by-step heading would be noise for a mode that creeps or stands
  (a 5 cm jitter at a stop line points anywhere); a mode that never gets ``heading_dist`` from its
  final point keeps the target's present heading. It is taken relative to the target's
  present heading and wrapped to (−π, π] (rad), so straight-on is 0 and the wrap is behind the target.

- ``var_yaw_10`` (rad²), ``var_speed_10`` ((m/s)²), ``var_acc_10`` ((m/s²)²): the population variance
  (``ddof = 0``, unweighted by probability) over the modes of final heading, average speed and
  average acceleration. A sample with a non-finite mode among them has NaN for all three, and so
  has their mean: there is no variance of points that are not points.
  Why σ²acc lands about 20× below the paper's (0.3 against 5.3–6.7 m²/s⁴) while σ²speed is within 2×:
  the average of the step accelerations telescopes to ``(s_F − s_1) / ((F − 1) Δt)``, the speed gained
  over 5.5 s, so its variance over the modes is var(s_F − s_1) / 30.25 — a thirtieth of the spread of
  the modes' speed changes, and necessarily far below σ²speed for modes that hold their speed. The
  paper's σ²acc exceeds its σ²speed in both rows of Table 5, which no reading that averages a mode's
  accelerations before the variance can give; a variance over the modes' unaveraged step accelerations
  (their jitter included) could. The paper's code publishes no diversity metric, so predzoo keeps the
  reading its words give and reports its values as not comparable with Table 5's.
- ``lanes_10``: the number of distinct final lanes. Each mode's final point (global frame) goes to the
  nearest lane pose of the map's :class:`~predzoo.data.lane_graph.MapLaneGraph` whose yaw agrees with
  the mode's final heading within ``lane_yaw`` (π/4) and that lies within ``lane_max_dist`` (5 m) —
  the rule the ground-truth traversal uses — and the modes' distinct ``lane_tokens`` are counted
  (lanes and lane connectors alike). A mode with no such pose reaches no lane and adds nothing.

:class:`MetricAccumulator` collects per-sample values batch by batch and averages at the end, so its
result does not depend on the batch size or the order of summation inside a batch.
"""

from __future__ import annotations

import math
from collections.abc import Mapping, Sequence
from typing import TYPE_CHECKING, Any

import numpy as np
import shapely
from scipy.spatial import cKDTree

from predzoo.evaluation.maps import EvalMaps, local_to_global
from predzoo.evaluation.raster import offroad_modes
from predzoo.geometry import wrap_angle

if TYPE_CHECKING:
    from predzoo.data.batch import Batch
    from predzoo.model.types import Prediction

KS: tuple[int, ...] = (1, 5, 10)
#: the most modes a challenge submission holds (``MAX_NUMBER_OF_MODES``): all that OffRoadRate scores.
SUBMISSION_MODES = 25
MISS_THRESHOLD = 2.0
DIVERSITY_K = 10
#: column order of tables: displacement, then offroad, then diversity.
METRIC_ORDER: tuple[str, ...] = (
    "minADE_1",
    "minADE_5",
    "minADE_10",
    "minFDE_1",
    "minFDE_5",
    "minFDE_10",
    "MissRate_2_1",
    "MissRate_2_5",
    "MissRate_2_10",
    "OffRoadRate",
    "OffRoadRatePolygon",
    "lanes_10",
    "var_yaw_10",
    "var_speed_10",
    "var_acc_10",
)


def as_numpy(x: Any) -> np.ndarray:
    """A float64 numpy copy of a tensor (any device) or array."""
    if hasattr(x, "detach"):
        import torch

        return x.detach().to("cpu", torch.float64).numpy()
    return np.asarray(x, np.float64)


def miss_key(k: int, threshold: float = MISS_THRESHOLD) -> str:
    """``MissRate_2_10`` for k = 10 at 2 m."""
    return f"MissRate_{threshold:g}_{k}"


# ------------------------------------------------------------------------------------------ displacement


def rank_modes(probs: np.ndarray) -> np.ndarray:
    """(B, K) mode indices, most likely first; equal probabilities keep their given order (stable).

    Not the devkit's ``np.flip(np.argsort(probs))``: that reverses (or, on AVX-512, scrambles) ties,
    so the decoder's tie-break would be lost. The submission makes ties strict instead, so both agree.
    """
    return np.argsort(-as_numpy(probs), axis=-1, kind="stable")


def top_modes(traj: np.ndarray, probs: np.ndarray, k: int) -> tuple[np.ndarray, np.ndarray]:
    """The ``min(k, K)`` most likely modes, most likely first: (B, k, F, 2) and (B, k)."""
    traj, probs = as_numpy(traj), as_numpy(probs)
    order = rank_modes(probs)[:, :k]
    return np.take_along_axis(traj, order[:, :, None, None], axis=1), np.take_along_axis(probs, order, 1)


def displacement_metrics(
    traj: np.ndarray,
    probs: np.ndarray,
    gt: np.ndarray,
    ks: Sequence[int] = KS,
    miss_threshold: float = MISS_THRESHOLD,
) -> dict[str, np.ndarray]:
    """Per-sample (B,) ``minADE_k``, ``minFDE_k`` and ``MissRate_<thr>_k`` for each k in ``ks``.

    :param traj: (B, K, F, 2) predictions; :param probs: (B, K); :param gt: (B, F, 2), same frame.
    """
    traj, probs, gt = as_numpy(traj), as_numpy(probs), as_numpy(gt)
    dist = np.linalg.norm(traj - gt[:, None], axis=-1)  # (B, K, F)
    broken = ~np.isfinite(traj).all(axis=-1)  # (B, K, F): a predicted point that is not a point
    if broken.any():
        dist = np.where(broken, np.inf, dist)  # infinitely far: a miss, never the best mode
    order = rank_modes(probs)
    ranked = {
        "minADE": np.take_along_axis(dist.mean(-1), order, 1),
        "minFDE": np.take_along_axis(dist[..., -1], order, 1),
        "miss": np.take_along_axis(dist.max(-1) >= miss_threshold, order, 1),
    }
    best = {name: np.minimum.accumulate(v, axis=1) for name, v in ranked.items()}  # best over the top-k
    num_modes = traj.shape[1]
    out: dict[str, np.ndarray] = {}
    for name in ("minADE", "minFDE"):
        for k in ks:
            out[f"{name}_{k}"] = best[name][:, min(k, num_modes) - 1]
    for k in ks:
        out[miss_key(k, miss_threshold)] = best["miss"][:, min(k, num_modes) - 1].astype(np.float64)
    return out


# ------------------------------------------------------------------------------------------ off-road


def densify(traj: np.ndarray, substeps: int) -> np.ndarray:
    """Insert ``substeps − 1`` evenly spaced points between consecutive points along axis −2."""
    if substeps <= 1:
        return traj
    u = np.arange(substeps) / substeps  # (S,)
    a, b = traj[..., :-1, None, :], traj[..., 1:, None, :]
    inner = (a + (b - a) * u[:, None]).reshape(*traj.shape[:-2], -1, traj.shape[-1])
    return np.concatenate([inner, traj[..., -1:, :]], axis=-2)


def offroad_polygon_modes(
    traj_global: np.ndarray, drivable: shapely.Geometry, substeps: int = 1
) -> np.ndarray:
    """(…) bool: True where a trajectory (…, F, 2, global frame) has any point off ``drivable`` — the
    polygon test of ``OffRoadRatePolygon``, not the devkit's (that is :func:`offroad_modes`).

    Boundary points are off-road (``contains`` excludes the boundary). ``drivable`` should be prepared
    (:func:`~predzoo.evaluation.maps.drivable_union` does it), or the test is much slower.
    """
    pts = densify(np.asarray(traj_global, np.float64), substeps)
    inside = shapely.contains_xy(drivable, pts[..., 0].ravel(), pts[..., 1].ravel()).reshape(pts.shape[:-1])
    return ~inside.all(axis=-1)


# ------------------------------------------------------------------------------------------ diversity


def mode_kinematics(traj: np.ndarray, dt: float = 0.5, heading_dist: float = 1.0) -> dict[str, np.ndarray]:
    """Per-mode (…) ``final_yaw`` (rad, relative to the target's present heading, wrapped),
    ``mean_speed`` (m/s) and ``mean_acc`` (m/s²) of agent-frame trajectories (…, F, 2).

    Paper §5: "the variance of final heading angle of the target vehicle (σ²yaw) for the set of K
    trajectories" and "the variance of average speeds (σ²speed) and accelerations (σ²acc)". The paper
    defines them in words only; the definitions here are in the module docstring. The present position
    (0, 0) is prepended so that the first step counts.
    """
    traj = as_numpy(traj)
    start = np.zeros((*traj.shape[:-2], 1, 2))
    path = np.concatenate([start, traj], axis=-2)  # (…, F + 1, 2), the present position first
    steps = np.diff(path, axis=-2)  # (…, F, 2)
    speed = np.linalg.norm(steps, axis=-1) / dt
    acc = np.diff(speed, axis=-1) / dt
    # final heading: from the latest earlier point at least heading_dist from the final point
    back = path[..., -1:, :] - path[..., :-1, :]  # (…, F, 2): final point minus each earlier point
    far = np.linalg.norm(back, axis=-1) >= heading_dist
    idx = np.arange(far.shape[-1])
    last = np.max(np.where(far, idx, -1), axis=-1)  # −1: never that far from its end
    chord = np.take_along_axis(back, np.maximum(last, 0)[..., None, None], axis=-2)[..., 0, :]
    final = np.where(last >= 0, np.arctan2(chord[..., 1], chord[..., 0]), np.pi / 2)  # π/2 = straight on
    mean_acc = acc.mean(-1) if acc.shape[-1] else np.zeros(speed.shape[:-1])
    return {"final_yaw": wrap_angle(final - np.pi / 2), "mean_speed": speed.mean(-1), "mean_acc": mean_acc}


def nearest_lanes(
    xy: np.ndarray,
    yaw: np.ndarray,
    tree: cKDTree,
    pose_yaw: np.ndarray,
    lane_of_pose: np.ndarray,
    yaw_threshold: float = math.pi / 4,
    max_dist: float = 5.0,
) -> np.ndarray:
    """(M,) lane index of the nearest lane pose within ``max_dist`` whose yaw is within ``yaw_threshold``
    of ``yaw``, −1 where none (and where ``xy`` or ``yaw`` is not finite); ``xy`` (M, 2) and ``yaw`` (M,)
    in the frame of ``tree`` (global).

    All pairs within ``max_dist`` come from one KD-tree join, so the answer is exact (no k-nearest cut).
    """
    xy = np.asarray(xy, np.float64)
    out = np.full(xy.shape[0], -1, np.int64)
    finite = np.flatnonzero(np.isfinite(xy).all(axis=-1) & np.isfinite(yaw))  # others reach no lane
    if finite.size == 0 or tree.n == 0:
        return out
    pairs = cKDTree(xy[finite]).sparse_distance_matrix(tree, max_dist, output_type="ndarray")
    if pairs.size == 0:
        return out
    i, j, d = finite[pairs["i"].astype(np.int64)], pairs["j"].astype(np.int64), pairs["v"]
    ok = np.abs(wrap_angle(yaw[i] - pose_yaw[j])) < yaw_threshold
    i, j, d = i[ok], j[ok], d[ok]
    if i.size == 0:
        return out
    order = np.lexsort((j, d, i))  # by point, then distance, then pose index (deterministic ties)
    i, j = i[order], j[order]
    first = np.concatenate([[True], i[1:] != i[:-1]])
    out[i[first]] = lane_of_pose[j[first]]
    return out


def count_distinct(ids: np.ndarray) -> np.ndarray:
    """(B,) number of distinct non-negative values per row of (B, K) ids (−1 = none, not counted)."""
    s = np.sort(ids, axis=1)
    valid = s >= 0
    new = np.concatenate([valid[:, :1], valid[:, 1:] & (s[:, 1:] != s[:, :-1])], axis=1)
    return new.sum(axis=1).astype(np.float64)


# ------------------------------------------------------------------------------------------ accumulator


class MetricAccumulator:
    """Scores batches of predictions and averages over every sample seen.

    ``update(prediction, batch)`` once per batch, then ``compute()``. Map-based metrics
    (``OffRoadRate``, ``lanes_10``) need ``maps``; without it they are left out.

    :param maps: drivable areas and lane graphs (:class:`~predzoo.evaluation.maps.EvalMaps`).
    :param ks: the k of ``minADE_k``, ``minFDE_k``, ``MissRate_2_k`` (default 1, 5, 10).
    :param miss_threshold: metres; a mode at least this far from the ground truth at some point misses.
    :param diversity_k: the top modes that offroad and diversity metrics look at (10).
    :param frequency_hz: the rate of the predicted points (2 Hz) for speeds and accelerations.
    :param heading_dist: metres of a mode's last movement that give its final heading (1).
    :param lane_yaw: yaw agreement (rad) of a final point with a lane pose (π/4).
    :param lane_max_dist: metres within which a final point may reach a lane pose (5).
    :param polygon_offroad: also report ``OffRoadRatePolygon`` (the exact-polygon test, not the paper's).
    :param offroad_substeps: for ``OffRoadRatePolygon``, this many points per step (1: the points only).
    """

    def __init__(
        self,
        maps: EvalMaps | None = None,
        ks: Sequence[int] = KS,
        miss_threshold: float = MISS_THRESHOLD,
        diversity_k: int = DIVERSITY_K,
        frequency_hz: float = 2.0,
        heading_dist: float = 1.0,
        lane_yaw: float = math.pi / 4,
        lane_max_dist: float = 5.0,
        polygon_offroad: bool = False,
        offroad_substeps: int = 1,
    ) -> None:
        self.maps = maps
        self.ks = tuple(ks)
        self.miss_threshold = miss_threshold
        self.diversity_k = diversity_k
        self.dt = 1.0 / frequency_hz
        self.heading_dist = heading_dist
        self.lane_yaw = lane_yaw
        self.lane_max_dist = lane_max_dist
        self.polygon_offroad = polygon_offroad
        self.offroad_substeps = offroad_substeps
        self.reset()

    def reset(self) -> None:
        """Forget every sample seen."""
        self._values: dict[str, list[np.ndarray]] = {key: [] for key in self.keys()}
        self._tokens: list[str] = []

    def keys(self) -> list[str]:
        """The metric names :meth:`compute` returns, in table order."""
        dk = self.diversity_k
        keys = [f"minADE_{k}" for k in self.ks] + [f"minFDE_{k}" for k in self.ks]
        keys += [miss_key(k, self.miss_threshold) for k in self.ks]
        if self.maps is not None:
            keys += ["OffRoadRate"] + (["OffRoadRatePolygon"] if self.polygon_offroad else [])
            keys += [f"lanes_{dk}"]
        return [*keys, f"var_yaw_{dk}", f"var_speed_{dk}", f"var_acc_{dk}"]

    @property
    def count(self) -> int:
        """Number of samples seen."""
        return len(self._tokens)

    @property
    def tokens(self) -> list[str]:
        """``instance_sample`` tokens of the samples seen, in order (rows of :meth:`per_sample`)."""
        return list(self._tokens)

    def score(self, prediction: Prediction, batch: Batch) -> dict[str, np.ndarray]:
        """Per-sample (B,) values of every metric for one batch, without accumulating them."""
        traj, probs = as_numpy(prediction.traj), as_numpy(prediction.probs)
        gt = as_numpy(batch.target_future)
        out = displacement_metrics(traj, probs, gt, self.ks, self.miss_threshold)

        top, _ = top_modes(traj, probs, self.diversity_k)  # (B, k, F, 2)
        kin = mode_kinematics(top, self.dt, self.heading_dist)
        dk = self.diversity_k
        # "the variance of final heading angle of the target vehicle (σ²yaw) for the set of K trajectories"
        out[f"var_yaw_{dk}"] = kin["final_yaw"].var(axis=1)
        # "the variance of average speeds (σ²speed) and accelerations (σ²acc) for the set of K trajectories"
        out[f"var_speed_{dk}"] = kin["mean_speed"].var(axis=1)
        out[f"var_acc_{dk}"] = kin["mean_acc"].var(axis=1)
        broken = ~np.isfinite(top).all(axis=(1, 2, 3))  # (B,): a top mode that is not a path
        if broken.any():
            for name in ("var_yaw", "var_speed", "var_acc"):
                out[f"{name}_{dk}"] = np.where(broken, np.nan, out[f"{name}_{dk}"])

        if self.maps is not None:
            origin = as_numpy(batch.origin)
            glob = local_to_global(top, origin)  # (B, k, F, 2)
            scored, _ = top_modes(traj, probs, SUBMISSION_MODES)  # what the submission holds
            scored = local_to_global(scored, origin)
            final_yaw = kin["final_yaw"] + origin[:, 2:3]  # relative → global heading
            offroad = np.zeros(scored.shape[:2], bool)
            polygon = np.zeros(top.shape[:2], bool)
            lanes = np.full(top.shape[:2], -1, np.int64)
            names = np.asarray(batch.map_names)
            # a mode with a non-finite point is off the drivable area; it is scored as the origin's
            # point, so that the spline and the polygon test see numbers, and then marked off-road
            scored_broken = ~np.isfinite(scored).all(axis=(-2, -1))
            glob_broken = ~np.isfinite(glob).all(axis=(-2, -1))
            if scored_broken.any():
                scored = np.where(scored_broken[..., None, None], origin[:, None, None, :2], scored)
            for name in sorted(set(batch.map_names)):  # one vectorised pass per map, not per sample
                rows = np.flatnonzero(names == name)
                offroad[rows] = offroad_modes(scored[rows], self.maps.drivable_raster(name))
                if self.polygon_offroad:
                    polygon[rows] = offroad_polygon_modes(
                        np.where(glob_broken[rows, :, None, None], origin[rows, None, None, :2], glob[rows]),
                        self.maps.drivable_area(name),
                        self.offroad_substeps,
                    )
                graph = self.maps.lane_graph(name)
                lanes[rows] = nearest_lanes(
                    glob[rows, :, -1].reshape(-1, 2),
                    final_yaw[rows].reshape(-1),
                    self.maps.pose_tree(name),
                    graph.poses[:, 2],
                    self.maps.lane_of_pose(name),
                    self.lane_yaw,
                    self.lane_max_dist,
                ).reshape(rows.size, -1)
            offroad |= scored_broken
            polygon |= glob_broken
            # "The offroad rate measures the fraction of predictions that are off the road" (the devkit's)
            out["OffRoadRate"] = offroad.mean(axis=1)
            if self.polygon_offroad:
                out["OffRoadRatePolygon"] = polygon.mean(axis=1)
            # "the average number of distinct final lanes reached"
            out[f"lanes_{dk}"] = count_distinct(lanes)
        return out

    def update(self, prediction: Prediction, batch: Batch) -> None:
        """Score one batch and keep its per-sample values."""
        values = self.score(prediction, batch)
        for key in self._values:
            self._values[key].append(values[key])
        self._tokens.extend(batch.tokens)

    def per_sample(self) -> dict[str, np.ndarray]:
        """(N,) values of every metric for every sample seen, rows in the order of :attr:`tokens`."""
        return {k: np.concatenate(v) if v else np.zeros(0) for k, v in self._values.items()}

    def compute(self) -> dict[str, float]:
        """The mean of every metric over the samples seen."""
        if not self._tokens:
            raise ValueError("MetricAccumulator.compute() called before any update()")
        return {k: float(np.mean(v)) for k, v in self.per_sample().items()}


# ------------------------------------------------------------------------------------------ tables

Results = Mapping[str, Mapping[str, float] | Sequence[Mapping[str, float]] | None]


def summarize(results: Results) -> dict[str, dict[str, tuple[float, float, int]] | None]:
    """Per model and metric: (mean, std, n) over the seeds' results (std: ``ddof = 1``, 0 for one run).

    A model may map to one result dict, a list of them (one per seed) or ``None`` (a failed run).
    """
    out: dict[str, dict[str, tuple[float, float, int]] | None] = {}
    for model, res in results.items():
        if res is None:
            out[model] = None
            continue
        runs = [res] if isinstance(res, Mapping) else list(res)
        keys = [k for k in dict.fromkeys(k for r in runs for k in r)]
        stats = {}
        for k in keys:
            vals = np.array([r[k] for r in runs if k in r], np.float64)
            std = float(vals.std(ddof=1)) if vals.size > 1 else 0.0
            stats[k] = (float(vals.mean()), std, int(vals.size))
        out[model] = stats
    return out


def _order_columns(keys: Sequence[str]) -> list[str]:
    rank = {k: i for i, k in enumerate(METRIC_ORDER)}
    return sorted(keys, key=lambda k: (rank.get(k, len(rank)), list(keys).index(k)))


def format_table(
    results: Results,
    columns: Sequence[str] | None = None,
    digits: int | Mapping[str, int] = 3,
    labels: Mapping[str, str] | None = None,
    model_header: str = "Model",
) -> str:
    """A Markdown table, one row per model: ``mean`` for one run, ``mean ± std`` over several seeds.

    :param results: model → metrics dict, list of metrics dicts (seeds) or ``None`` (shown as failed).
    :param columns: metric keys to show, in order; default every key seen, in :data:`METRIC_ORDER`.
    :param digits: decimals, one for all or per column (default 3).
    :param labels: column headers by key (default the keys themselves).
    """
    stats = summarize(results)
    if columns is None:
        seen = dict.fromkeys(k for s in stats.values() if s for k in s)
        columns = _order_columns(list(seen))
    labels = labels or {}
    header = [model_header, *(labels.get(c, c) for c in columns)]
    lines = ["| " + " | ".join(header) + " |", "|" + "|".join([":---"] + ["---:"] * len(columns)) + "|"]
    for model, s in stats.items():
        cells = [model]
        for c in columns:
            d = digits.get(c, 3) if isinstance(digits, Mapping) else digits
            if s is None:
                cells.append("failed" if c == columns[0] else "–")
            elif c not in s:
                cells.append("–")
            else:
                mean, std, n = s[c]
                cells.append(f"{mean:.{d}f} ± {std:.{d}f}" if n > 1 else f"{mean:.{d}f}")
        lines.append("| " + " | ".join(cells) + " |")
    return "\n".join(lines)


def devkit_probabilities(probs: np.ndarray) -> np.ndarray:
    """(B, K) float64 copy of ranked probabilities (non-increasing rows), made strictly decreasing.

    From the last mode backwards: ``q_K = p_K`` and ``q_i = max(p_i, nextafter(q_{i+1}, +inf))``. So
    ``q >= p``, ``q`` differs from ``p`` only inside runs of ties (by a few ULPs), and any sort by
    ``q`` — stable or not, ascending then flipped as the devkit does — gives the order of the rows.
    A loop over the K columns, vectorised over B.
    """
    q = as_numpy(probs).copy()
    if q.ndim != 2:
        raise ValueError(f"probabilities must be (B, K), got shape {q.shape}")
    if np.any(np.diff(q, axis=1) > 0):
        raise ValueError("probabilities must be ranked (non-increasing along each row)")
    for i in range(q.shape[1] - 2, -1, -1):
        q[:, i] = np.maximum(q[:, i], np.nextafter(q[:, i + 1], np.inf))
    return q


def non_finite(metrics: Mapping[str, Any]) -> list[str]:
    """The names of the metrics whose value is NaN or infinite (a model that predicted such points)."""
    return [name for name, value in metrics.items() if isinstance(value, float) and not math.isfinite(value)]


def json_metrics(metrics: Mapping[str, Any]) -> dict[str, Any]:
    """``metrics`` for JSON, which has no NaN or infinity: a non-finite value is written as null."""
    broken = set(non_finite(metrics))
    return {name: None if name in broken else value for name, value in metrics.items()}
