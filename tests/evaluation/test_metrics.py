"""Metrics: hand-computed cases, the fixture's geometry (off-road, distinct lanes), determinism, and
agreement with the devkit's ``nuscenes.eval.prediction.metrics`` on the same predictions."""

from __future__ import annotations

import math
from types import SimpleNamespace

import numpy as np
import pytest
import shapely
import torch
from nuscenes.eval.prediction.data_classes import Prediction as DevkitPrediction
from nuscenes.eval.prediction.metrics import MinADEK, MinFDEK, MissRateTopK, RowMean
from predzoo_plugins.datasets.nuscenes.evaluation import NuScenesEvalMaps

from predzoo.data.batch import collate
from predzoo.evaluation.maps import drivable_union, global_to_local
from predzoo.evaluation.metrics import (
    METRIC_ORDER,
    MetricAccumulator,
    count_distinct,
    devkit_probabilities,
    displacement_metrics,
    format_table,
    mode_kinematics,
    nearest_lanes,
    offroad_polygon_modes,
    rank_modes,
    summarize,
)
from predzoo.model.types import Prediction
from predzoo.synth.fixture import LANES, MAP_NAME, X_RIGHT

F = 12
T = np.arange(1, F + 1) * 0.5  # seconds of each future point


def straight(speed: float, x: float = 0.0) -> np.ndarray:
    """(F, 2) constant speed along +y (the target's heading)."""
    return np.stack([np.full(F, x), speed * T], axis=1)


def fake_batch(gt: np.ndarray, origin: np.ndarray | None = None, map_name: str = MAP_NAME):
    """The fields of a Batch that the metrics read."""
    b = gt.shape[0]
    origin = np.zeros((b, 3)) if origin is None else origin
    return SimpleNamespace(
        target_future=torch.as_tensor(gt, dtype=torch.float32),
        origin=torch.as_tensor(origin, dtype=torch.float64),
        tokens=[f"i{i}_s{i}" for i in range(b)],
        map_names=[map_name] * b,
    )


def pred(traj: np.ndarray, probs: np.ndarray) -> Prediction:
    return Prediction(traj=torch.as_tensor(traj), probs=torch.as_tensor(probs))


# ----------------------------------------------------------------------------------- hand cases


def test_probabilities_decide_which_mode_is_top_1():
    gt = straight(8.0)[None]
    near = gt[0] + [0.0, 1.0]  # 1 m off at every point: ADE = FDE = 1, a hit
    far = gt[0] + [3.0, 0.0]  # 3 m off: ADE = FDE = 3, a miss
    traj = np.stack([near, far])[None]
    out = displacement_metrics(traj, np.array([[0.3, 0.7]]), gt)
    assert out["minADE_1"][0] == pytest.approx(3.0) and out["minFDE_1"][0] == pytest.approx(3.0)
    assert out["MissRate_2_1"][0] == 1.0
    # k beyond the two modes is clamped to 2, as the devkit does
    assert out["minADE_5"][0] == pytest.approx(1.0) and out["minADE_10"][0] == pytest.approx(1.0)
    assert out["MissRate_2_5"][0] == 0.0 and out["MissRate_2_10"][0] == 0.0
    swapped = displacement_metrics(traj, np.array([[0.7, 0.3]]), gt)
    assert swapped["minADE_1"][0] == pytest.approx(1.0) and swapped["MissRate_2_1"][0] == 0.0


def test_ade_and_fde_are_mean_and_final_distances():
    gt = straight(8.0)[None]
    ramp = gt[0] + np.stack([np.zeros(F), np.arange(F, dtype=float)], axis=1)  # 0, 1, …, 11 m off
    out = displacement_metrics(ramp[None, None], np.ones((1, 1)), gt)
    assert out["minADE_1"][0] == pytest.approx(5.5)
    assert out["minFDE_1"][0] == pytest.approx(11.0)


@pytest.mark.parametrize(("offset", "miss"), [(1.9, 0.0), (2.0, 1.0), (2.1, 1.0)])
def test_a_mode_exactly_2_m_away_is_a_miss_as_in_the_devkit(offset, miss):
    gt = straight(8.0)[None]
    mode = gt[0].copy()
    mode[6, 0] += offset  # one point off by `offset`, all others exact
    out = displacement_metrics(mode[None, None], np.ones((1, 1)), gt)
    assert out["MissRate_2_1"][0] == miss
    devkit = MissRateTopK([1], [RowMean()], tolerance=2.0)(
        gt[0], DevkitPrediction("i", "s", mode[None], np.ones(1))
    )
    assert devkit[0, 0] == miss


def test_kinematic_variances_on_a_hand_case():
    # mode 0: 10 m/s straight on; mode 1: 6 m/s straight on; mode 2: straight on from rest at
    # +2 m/s²; mode 3: 8 m/s to the target's right (final heading −π/2 relative to its own)
    accel = np.stack([np.zeros(F), 0.5 * 2.0 * T**2], axis=1)
    right = np.stack([8.0 * T, np.zeros(F)], axis=1)
    traj = np.stack([straight(10.0), straight(6.0), accel, right])
    kin = mode_kinematics(traj)
    np.testing.assert_allclose(kin["mean_speed"][:2], [10.0, 6.0])
    # step speeds of uniform acceleration from rest: a·Δt·(2t − 1)/2, mean over 12 steps = a·Δt·6
    assert kin["mean_speed"][2] == pytest.approx(2.0 * 0.5 * 6)
    np.testing.assert_allclose(kin["mean_acc"], [0.0, 0.0, 2.0, 0.0], atol=1e-12)
    np.testing.assert_allclose(kin["final_yaw"], [0.0, 0.0, 0.0, -math.pi / 2], atol=1e-12)

    acc = MetricAccumulator()
    acc.update(pred(traj[None], np.full((1, 4), 0.25)), fake_batch(straight(8.0)[None]))
    r = acc.compute()
    speeds = np.array([10.0, 6.0, 6.0, 8.0])
    assert r["var_speed_10"] == pytest.approx(speeds.var())  # population variance, ddof = 0
    assert r["var_acc_10"] == pytest.approx(np.var([0.0, 0.0, 2.0, 0.0]))
    assert r["var_yaw_10"] == pytest.approx(np.var([0.0, 0.0, 0.0, -math.pi / 2]))
    assert "OffRoadRate" not in r and "lanes_10" not in r  # no maps given


def test_a_standing_mode_keeps_the_present_heading():
    still = np.zeros((F, 2))
    creep = straight(10.0)
    creep[-3:] = creep[-4] + np.array([[0.05, 0.0], [0.1, 0.0], [0.15, 0.0]])  # stops, then jitters sideways
    inch = np.stack([np.linspace(0.0, 0.3, F), np.zeros(F)], axis=1)  # 0.3 m sideways in 6 s: no heading
    kin = mode_kinematics(np.stack([still, creep, inch]))
    # the jitter is only 0.15 m of the last metre-plus of path (5 m, the last real step): barely turns it
    np.testing.assert_allclose(kin["final_yaw"], [0.0, -math.atan2(0.15, 5.0), 0.0], atol=1e-12)
    assert kin["mean_speed"][0] == 0.0


def test_final_heading_is_the_direction_of_the_last_metre_of_movement():
    left_turn = straight(6.0)
    left_turn[-2:] = left_turn[-3] + np.array([[-3.0, 0.0], [-6.0, 0.0]])  # ends heading to the left (−x)
    right_turn = straight(6.0)
    right_turn[-1] = right_turn[-2] + np.array([1.5, 0.0])  # the last 1.5 m to the right (+x)
    reverse = -straight(2.0)  # backwards along the heading: ±π, wrapped to π
    # a 45° move to (2, 2), then 20 cm straight on: the last point ≥ 1 m from the end is the start
    diagonal = np.zeros((F, 2))
    diagonal[:] = [2.0, 2.0]
    diagonal[-1] = [2.0, 2.2]
    kin = mode_kinematics(np.stack([left_turn, right_turn, reverse, diagonal]))
    expected = [math.pi / 2, -math.pi / 2, math.pi, math.atan2(2.2, 2.0) - math.pi / 2]
    np.testing.assert_allclose(kin["final_yaw"], expected, atol=1e-12)
    # with a 10 cm threshold the 20 cm creep straight on is the last movement: heading 0
    short = mode_kinematics(diagonal[None], heading_dist=0.1)["final_yaw"]
    np.testing.assert_allclose(short, [0.0], atol=1e-12)


def test_heading_variance_on_distinct_turns():
    left = straight(6.0)
    left[-1] = left[-2] + [-3.0, 0.0]
    right = straight(6.0)
    right[-1] = right[-2] + [3.0, 0.0]
    modes = np.stack([straight(6.0), left, right, straight(6.0)])
    acc = MetricAccumulator()
    acc.update(pred(modes[None], np.full((1, 4), 0.25)), fake_batch(straight(6.0)[None]))
    r = acc.compute()
    assert r["var_yaw_10"] == pytest.approx(np.var([0.0, math.pi / 2, -math.pi / 2, 0.0]))  # π²/8
    assert r["var_yaw_10"] == pytest.approx(math.pi**2 / 8)


def test_only_the_top_10_modes_count_for_diversity():
    modes = np.stack([straight(5.0)] * 10 + [straight(20.0)])  # the odd one out is the least likely
    probs = np.array([[0.095] * 10 + [0.05]])
    acc = MetricAccumulator()
    acc.update(pred(modes[None], probs), fake_batch(straight(5.0)[None]))
    assert acc.compute()["var_speed_10"] == pytest.approx(0.0)


def test_count_distinct_ignores_no_lane():
    ids = np.array([[3, 3, 1, -1], [-1, -1, -1, -1], [0, 1, 2, 3]])
    np.testing.assert_array_equal(count_distinct(ids), [2, 0, 4])


# ----------------------------------------------------------------------------------- off-road


def test_offroad_on_a_hand_made_polygon():
    box = shapely.Polygon(
        [(0, 0), (10, 0), (10, 10), (0, 10)], holes=[[(0.5, 4.9), (9.5, 4.9), (9.5, 5.1), (0.5, 5.1)]]
    )
    area = drivable_union([box])
    ys = np.array([1, 2, 3, 4, 6, 7, 8, 9, 9.5, 9.6, 9.7, 9.8], float)
    inside = np.stack([np.full(F, 2.0), ys], axis=1)  # jumps over the hole between y = 4 and 6
    outside = inside.copy()
    outside[-1] = [2.0, 10.5]
    boundary = inside.copy()
    boundary[-1] = [10.0, 9.8]  # on the edge: not contained, so off-road
    traj = np.stack([inside, outside, boundary])
    np.testing.assert_array_equal(offroad_polygon_modes(traj, area), [False, True, True])
    # with sub-points along each step, the jump over the hole is caught
    np.testing.assert_array_equal(offroad_polygon_modes(traj[:1], area, substeps=4), [True])


@pytest.fixture(scope="module")
def val_samples(adapter):
    return [adapter.build(t)[0] for t in adapter.split_tokens("mini_val")]


@pytest.fixture(scope="module")
def maps(adapter):
    return NuScenesEvalMaps.from_adapter(adapter)


def test_offroad_on_the_fixture_lane_vs_30_m_aside(val_samples, maps):
    # targets on the approach, heading north, with 24 m of straight lane ahead
    chosen = [s for s in val_samples if s.origin[1] < 530 and abs(s.origin[2] - math.pi / 2) < 0.05]
    assert len(chosen) >= 5
    batch = collate(chosen)
    along = straight(2.0)  # 2 m/s straight on: stays on the approach
    aside = straight(2.0, x=30.0)  # the same, 30 m to the right: off the road
    traj = np.broadcast_to(np.stack([along, aside, along, along]), (len(chosen), 4, F, 2))
    acc = MetricAccumulator(maps=maps)
    acc.update(pred(traj.copy(), np.tile([0.4, 0.3, 0.2, 0.1], (len(chosen), 1))), batch)
    assert acc.per_sample()["OffRoadRate"] == pytest.approx(np.full(len(chosen), 0.25))
    # the walkway beside the road is not drivable
    walkway = np.array([[[594.5, 540.0], [594.5, 541.0]], [[X_RIGHT, 540.0], [X_RIGHT, 541.0]]])
    np.testing.assert_array_equal(offroad_polygon_modes(walkway, maps.drivable_area(MAP_NAME)), [True, False])


# ----------------------------------------------------------------------------------- distinct lanes


def along_route(keys: tuple[str, ...], s: np.ndarray) -> np.ndarray:
    """Global points at arc lengths ``s`` along the concatenated centrelines of ``keys``."""
    line = np.concatenate([LANES[keys[0]]] + [LANES[k][1:] for k in keys[1:]])
    cum = np.concatenate([[0.0], np.cumsum(np.hypot(*np.diff(line, axis=0).T))])
    return np.stack([np.interp(s, cum, line[:, 0]), np.interp(s, cum, line[:, 1])], axis=1)


def test_modes_ending_on_the_three_exits_reach_three_lanes(val_samples, maps):
    sample = val_samples[0]
    s = 60.0 + 4.0 * np.arange(1, F + 1)  # from the junction to 48 m past it
    left = along_route(("approach_left", "conn_left", "exit_left"), s)
    straight_on = along_route(("approach_left", "conn_straight", "exit_straight"), s)
    right = along_route(("approach_right", "conn_right", "exit_right"), s)
    nowhere = right + np.array([0.0, 400.0])  # far from every lane
    glob = np.stack([left, straight_on, right, left + 0.3, nowhere])
    traj = global_to_local(glob[None], sample.origin[None])
    acc = MetricAccumulator(maps=maps)
    acc.update(pred(traj, np.array([[0.3, 0.25, 0.2, 0.15, 0.1]])), collate([sample]))
    assert acc.compute()["lanes_10"] == 3.0

    graph = maps.lane_graph(MAP_NAME)
    tokens = graph.lane_tokens
    lane_of_pose = maps.lane_of_pose(MAP_NAME)
    ends = glob[:, -1]
    yaws = np.array([math.pi, math.pi / 2, 0.0, math.pi, 0.0])
    ids = nearest_lanes(ends, yaws, maps.pose_tree(MAP_NAME), graph.poses[:, 2], lane_of_pose)
    assert ids[4] == -1 and ids[0] == ids[3]
    assert len({tokens[i] for i in ids[:3]}) == 3
    # a final heading across the straight exit finds no lane: direction matters
    across = nearest_lanes(
        ends[1:2], np.array([0.0]), maps.pose_tree(MAP_NAME), graph.poses[:, 2], lane_of_pose
    )
    assert across[0] == -1


# ----------------------------------------------------------------------------------- accumulator


def random_prediction(batch, k: int, seed: int, tie_levels: int | None = None) -> Prediction:
    """Modes scattered around the ground truth at several scales, so hits and misses both occur."""
    g = torch.Generator().manual_seed(seed)
    b = batch.size
    scale = torch.tensor([0.2, 0.6, 1.5, 4.0])[torch.randint(0, 4, (b, k, 1, 1), generator=g)]
    traj = batch.target_future[:, None] + scale * torch.randn(b, k, F, 2, generator=g).cumsum(2) / 3
    logits = torch.randn(b, k, generator=g)
    if tie_levels:
        logits = torch.randint(0, tie_levels, (b, k), generator=g).float()
    probs = torch.softmax(logits, -1)
    order = probs.argsort(-1, descending=True)
    return Prediction(
        traj=torch.take_along_dim(traj, order[:, :, None, None], 1),
        probs=torch.take_along_dim(probs, order, 1),
    )


def test_results_do_not_depend_on_batching(val_samples, maps):
    full = collate(val_samples)
    prediction = random_prediction(full, 10, seed=1)
    whole = MetricAccumulator(maps=maps)
    whole.update(prediction, full)
    pieces = MetricAccumulator(maps=maps)
    for lo in range(0, len(val_samples), 16):
        hi = min(lo + 16, len(val_samples))
        part = Prediction(traj=prediction.traj[lo:hi], probs=prediction.probs[lo:hi])
        pieces.update(part, collate(val_samples[lo:hi]))
    assert whole.compute() == pieces.compute()
    assert list(whole.compute()) == [k for k in METRIC_ORDER if k in whole.compute()]
    assert whole.tokens == [s.token for s in val_samples] and whole.count == len(val_samples)
    again = MetricAccumulator(maps=maps)
    again.update(prediction, full)
    assert again.compute() == whole.compute()
    with pytest.raises(ValueError, match="before any update"):
        MetricAccumulator().compute()


@pytest.mark.parametrize(("k", "tie_levels"), [(10, None), (5, None), (1, None), (10, 3)])
def test_agrees_with_the_devkit(val_samples, k, tie_levels):
    batch = collate(val_samples)
    prediction = random_prediction(batch, k, seed=k + 7, tie_levels=tie_levels)
    acc = MetricAccumulator()
    acc.update(prediction, batch)
    ours = acc.compute()

    ks = [1, 5, 10]
    metrics = [
        MinADEK(ks, [RowMean()]),
        MinFDEK(ks, [RowMean()]),
        MissRateTopK(ks, [RowMean()], tolerance=2.0),
    ]
    traj, probs = prediction.traj.double().numpy(), prediction.probs.double().numpy()
    gt = batch.target_future.double().numpy()

    def devkit_scores(p: np.ndarray) -> dict[str, np.ndarray]:
        rows = {m.name: [] for m in metrics}
        for i, token in enumerate(batch.tokens):
            instance, sample = token.split("_")
            dp = DevkitPrediction(instance, sample, traj[i], p[i])
            for m in metrics:
                rows[m.name].append(m(gt[i], dp)[0])
        return {m.name: RowMean()(np.stack(rows[m.name])) for m in metrics}

    devkit = devkit_scores(devkit_probabilities(probs))  # what the submission writes
    for j, kk in enumerate(ks):
        assert ours[f"minADE_{kk}"] == pytest.approx(devkit["MinADEK"][j], abs=1e-6)
        assert ours[f"minFDE_{kk}"] == pytest.approx(devkit["MinFDEK"][j], abs=1e-6)
        assert ours[f"MissRate_2_{kk}"] == pytest.approx(devkit["MissRateTopK_2.0"][j], abs=1e-6)
    assert 0.0 < ours["MissRate_2_1"] < 1.0  # the case is not degenerate
    if tie_levels:  # the raw tied probabilities: the devkit's flipped argsort reorders the ties
        raw = devkit_scores(probs)
        assert abs(ours["minADE_1"] - raw["MinADEK"][0]) > 1e-3


def test_tied_modes_keep_the_given_order():
    gt = straight(8.0)[None]
    modes = np.stack([gt[0] + [0.0, 1.0], gt[0] + [3.0, 0.0], gt[0] + [0.5, 0.0]])[None]
    out = displacement_metrics(modes, np.array([[0.4, 0.4, 0.2]]), gt)
    assert out["minADE_1"][0] == pytest.approx(1.0)  # the first of the tied pair is the top mode
    np.testing.assert_array_equal(rank_modes(np.array([[0.2, 0.4, 0.4, 0.0, 0.0]])), [[1, 2, 0, 3, 4]])


def test_written_probabilities_are_strictly_decreasing_and_nearly_unchanged():
    p = np.array([[0.3, 0.3, 0.3, 0.1, 0.0, 0.0], [0.5, 0.25, 0.25, 0.0, 0.0, 0.0]])
    q = devkit_probabilities(p)
    assert np.all(np.diff(q, axis=1) < 0) and np.all(q >= p)
    np.testing.assert_allclose(q, p, rtol=0, atol=1e-15)
    assert q[0, 3] == 0.1 and q[1, 0] == 0.5 and q[0, 5] == 0.0  # untied values are kept exactly
    for row in q:  # the devkit's ranking of the written values is the given order
        np.testing.assert_array_equal(np.flip(np.argsort(row)), np.arange(6))
    with pytest.raises(ValueError, match="ranked"):
        devkit_probabilities(np.array([[0.1, 0.9]]))


# ----------------------------------------------------------------------------------- tables


def test_markdown_table_with_seeds_and_a_failed_model():
    results = {
        "pgp": [{"minADE_5": 1.0, "MissRate_2_5": 0.5}, {"minADE_5": 1.2, "MissRate_2_5": 0.7}],
        "mtp": {"MissRate_2_5": 0.75, "minADE_5": 1.5},
        "broken": None,
    }
    table = format_table(results, digits=2)
    lines = table.strip().splitlines()
    assert lines[0] == "| Model | minADE_5 | MissRate_2_5 |"
    assert lines[2] == "| pgp | 1.10 ± 0.14 | 0.60 ± 0.14 |"
    assert lines[3] == "| mtp | 1.50 | 0.75 |"
    assert lines[4] == "| broken | failed | – |"
    assert summarize(results)["pgp"]["minADE_5"][2] == 2
    assert format_table(results, columns=["minADE_5"]).splitlines()[0] == "| Model | minADE_5 |"


def test_validation_kinematics_follow_the_caches_frequency(fixture_caches):
    """Speeds are displacement × frequency: the same predictions at twice the rate have four times the
    speed variance (AV2 caches are 10 Hz, not nuScenes' 2 Hz)."""
    import torch

    from predzoo.data.dataset import CacheDataset, make_loader
    from predzoo.evaluation.evaluate import evaluate_loader
    from predzoo.registry import build_predictor

    torch.manual_seed(0)
    model = build_predictor("gat2", "pgp", train_samples=20, eval_samples=20)
    loader = make_loader(CacheDataset(fixture_caches[1]), 8)
    at2, at4 = (evaluate_loader(model, loader, seed=0, frequency_hz=hz) for hz in (2.0, 4.0))
    assert at4["minADE_10"] == at2["minADE_10"]
    assert at4["var_speed_10"] == pytest.approx(4 * at2["var_speed_10"], rel=1e-9)
