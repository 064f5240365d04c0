"""The nuScenes adapter on the known-geometry fixture: lane graph, frames, traversals, bad input."""

from __future__ import annotations

import itertools
import json
import math
import shutil
from collections import Counter
from collections.abc import Iterator

import numpy as np
import pytest
from nuscenes.prediction import PredictHelper
from predzoo_plugins.datasets.nuscenes.adapter import NuScenesAdapter, SkipSample

from predzoo.data.scene import ground_truth_traversal as _ground_truth_traversal
from predzoo.errors import DatarootError
from predzoo.scene_config import SceneConfig
from predzoo.schema import END, SceneSample
from predzoo.synth import fixture as fx

TOKENS = fx.fixture_tokens()
TRAIN_SCENE = fx.SCENE_SPLITS["mini_train"]


def token(agent: str, frame: int, scene: str = TRAIN_SCENE) -> str:
    return f"{TOKENS.instances[(scene, agent)]}_{TOKENS.samples[scene][frame]}"


@pytest.fixture(scope="module")
def graph(adapter):
    return adapter.lane_graph(fx.MAP_NAME)


def nodes_of(graph, key: str) -> np.ndarray:
    lane = graph.lane_tokens.index(TOKENS.lanes[key])
    return np.flatnonzero(graph.lane_of_node == lane)


def test_every_lane_becomes_the_fewest_nodes_of_at_most_20_poses(graph):
    assert len(graph.lane_tokens) == len(fx.LANES)
    lengths = np.diff(graph.offsets)
    for key, metres in fx.LANE_LENGTHS.items():
        nodes = nodes_of(graph, key)
        poses = math.ceil(metres - 1e-9) + 1  # 1 m spacing, both ends kept
        assert lengths[nodes].sum() == poses, key
        assert len(nodes) == math.ceil(poses / 20), key
        assert lengths[nodes].max() <= 20 and lengths[nodes].max() - lengths[nodes].min() <= 1, key
        xy = graph.poses[graph.offsets[nodes[0]] : graph.offsets[nodes[-1] + 1], :2]
        np.testing.assert_allclose(xy[0], fx.LANES[key][0], atol=1e-6)
        np.testing.assert_allclose(xy[-1], fx.LANES[key][-1], atol=1e-6)
        assert np.linalg.norm(np.diff(xy, axis=0), axis=1).max() <= 1.0 + 1e-9
    # the 60 m approach: 61 poses in 4 nodes
    assert lengths[nodes_of(graph, "approach_left")].tolist() == [16, 15, 15, 15]


def test_successor_edges_follow_the_lanes_and_their_connectivity(graph):
    succ = {tuple(e) for e in graph.succ.tolist()}
    expected = set()
    for key, outs in fx.OUTGOING.items():
        nodes = nodes_of(graph, key).tolist()
        expected |= set(itertools.pairwise(nodes))
        expected |= {(nodes[-1], int(nodes_of(graph, out)[0])) for out in outs}
    assert succ == expected


def test_proximal_edges_join_the_parallel_lanes_and_never_cross_the_junction(graph):
    lane_key = {int(n): key for key in fx.LANES for n in nodes_of(graph, key)}
    pairs = {(lane_key[u], lane_key[v]) for u, v in graph.prox.tolist()}
    assert ("approach_left", "approach_right") in pairs and ("approach_right", "approach_left") in pairs
    exits = {"exit_left", "exit_straight", "exit_right"}
    assert not any(a in exits or b in exits for a, b in pairs), "an exit lane got a proximal edge"
    # symmetric and never a successor edge in either direction
    prox = {tuple(e) for e in graph.prox.tolist()}
    assert all((v, u) in prox for u, v in prox)
    succ = {tuple(e) for e in graph.succ.tolist()}
    assert not prox & (succ | {(v, u) for u, v in succ})


def test_flags_mark_the_poses_on_the_stop_line_and_the_crosswalk(graph):
    x, y = graph.poses[:, 0], graph.poses[:, 1]
    on_road = (x > 596.5) & (x < 603.5)
    stop = on_road & (y > fx.STOP_LINE[:, 1].min()) & (y < fx.STOP_LINE[:, 1].max())
    cross = on_road & (y > fx.CROSSWALK[:, 1].min()) & (y < fx.CROSSWALK[:, 1].max())
    np.testing.assert_array_equal(graph.poses[:, 3] == 1, stop)
    np.testing.assert_array_equal(graph.poses[:, 4] == 1, cross)
    assert stop.sum() == 2 and cross.sum() == 8  # two lanes × (1 and 4) poses at 1 m spacing


def test_target_heading_maps_to_plus_y(adapter):
    sample, _ = adapter.build(token("straight", 16))
    np.testing.assert_allclose(sample.target_hist[-1, :2], 0.0, atol=1e-6)
    assert (np.diff(sample.target_hist[:, 1]) > 0).all(), "history should approach from −y"
    assert np.abs(sample.target_future[:, 0]).max() < 0.05 and sample.target_future[-1, 1] > 20
    # lane poses under the target head +y (yaw π/2)
    near = np.linalg.norm(sample.node_poses[:, :2], axis=1) < 1.5
    np.testing.assert_allclose(sample.node_poses[near, 2], math.pi / 2, atol=1e-3)


def test_history_and_motion_states_match_the_devkit(adapter):
    helper = PredictHelper(adapter.nusc)
    instance, sample_tok = token("left_turner", fx.LEFT_TURN_FRAME).split("_")
    sample, _ = adapter.build(f"{instance}_{sample_tok}")
    past = helper.get_past_for_agent(instance, sample_tok, 2.0, in_agent_frame=True)
    future = helper.get_future_for_agent(instance, sample_tok, 6.0, in_agent_frame=True)
    np.testing.assert_allclose(sample.target_future, future, atol=1e-4)
    np.testing.assert_allclose(sample.target_hist[:-1, :2][::-1], past, atol=1e-4)
    for step, ann in enumerate(
        helper.get_past_for_agent(instance, sample_tok, 2.0, False, just_xy=False)[::-1]
    ):
        speed = helper.get_velocity_for_agent(instance, ann["sample_token"])
        accel = helper.get_acceleration_for_agent(instance, ann["sample_token"])
        rate = helper.get_heading_change_rate_for_agent(instance, ann["sample_token"])
        want = np.nan_to_num([speed, accel, rate])
        np.testing.assert_allclose(sample.target_hist[step, 2:5], want, atol=1e-4)


def lane_route(adapter, sample) -> list[tuple[str, int]]:
    """(lane key, whole-map node) of every ground-truth node: a node's middle pose lies on one lane only."""
    graph = adapter.lane_graph(fx.MAP_NAME)
    keys = {v: k for k, v in TOKENS.lanes.items()}
    offsets = sample.node_offsets()
    origin, yaw = sample.origin[:2], sample.origin[2]
    c, s = math.cos(math.pi / 2 - yaw), math.sin(math.pi / 2 - yaw)
    out = []
    for n in sample.gt_node_seq:
        local = sample.node_poses[offsets[n] + sample.node_lengths[n] // 2, :2].astype(np.float64)
        glob = np.array([[c, s], [-s, c]]) @ local + origin
        pose = int(np.argmin(np.linalg.norm(graph.poses[:, :2] - glob, axis=1)))
        node = int(np.searchsorted(graph.offsets, pose, side="right") - 1)
        out.append((keys[graph.lane_tokens[graph.lane_of_node[node]]], node))
    return out


def test_ground_truth_traversal_of_the_left_turner_runs_through_the_left_connector(adapter):
    # at LEFT_TURN_FRAME the 6 s future ends 1.06 m into exit_left: within the 1.5 m the walk keeps its
    # node (the reference's hysteresis), so that future ends on the connector; one frame later it does not
    sample, _ = adapter.build(token("left_turner", fx.LEFT_TURN_FRAME))
    assert [key for key, _ in lane_route(adapter, sample)][-1] == "conn_left"
    sample, _ = adapter.build(token("left_turner", fx.LEFT_TURN_FRAME + 1))
    route = list(dict.fromkeys(key for key, _ in lane_route(adapter, sample)))
    assert route == ["approach_left", "conn_left", "exit_left"]
    # visited edges follow the sequence and the path ends in the end state
    assert sample.gt_edges[-1].tolist() == [sample.gt_node_seq[-1], END]
    succ = {tuple(e) for e in sample.succ_edges.tolist()}
    for u, v in itertools.pairwise(sample.gt_node_seq.tolist()):
        assert (u, v) in succ
        assert [u, v] in sample.gt_edges.tolist()


def crossing_frames() -> list[tuple[str, int, str]]:
    """(agent, frame, turn) for every vehicle frame whose first 0.5 s crosses from approach into junction."""
    turns = {
        "straight": "straight",
        "right_turner": "right",
        "left_turner": "left",
        "lane_changer": "straight",
    }
    out = []
    for agent, turn in turns.items():
        for frame in range(fx.NUM_SAMPLES - 12):
            y = fx._poses(fx._MOTIONS[agent], np.array([frame, frame + 1]) / 2.0)[:, 1]
            if y[0] < fx.Y_JUNCTION <= y[1]:
                out.append((agent, frame, turn))
    return out


@pytest.mark.parametrize(("agent", "frame", "turn"), crossing_frames())
def test_a_target_crossing_into_the_junction_within_0_5_s_keeps_its_start_node(adapter, agent, frame, turn):
    # the old 2 Hz matching started these at the connector: the first routing decision had no loss
    sample, _ = adapter.build(token(agent, frame))
    route = lane_route(adapter, sample)
    lanes = list(dict.fromkeys(key for key, _ in route))
    approach = "approach_right" if turn == "right" else "approach_left"
    assert lanes == [approach, f"conn_{turn}", f"exit_{turn}"]
    assert sample.gt_node_seq[0] in sample.start_nodes
    first_edge = sample.gt_edges[0].tolist()
    assert first_edge == sample.gt_node_seq[:2].tolist(), "the approach → connector decision is supervised"


def test_a_lane_change_takes_one_proximal_edge_then_follows_the_new_lane(adapter, graph):
    sample, _ = adapter.build(token("lane_changer", fx.LANE_CHANGE_FRAME))
    route = lane_route(adapter, sample)
    right, left = nodes_of(graph, "approach_right").tolist(), nodes_of(graph, "approach_left").tolist()
    # A → A2 (the left lane's node beside A), then A2 → B2 (the next node of the left lane)
    change = next(i for i, (key, _) in enumerate(route) if key == "approach_left")
    a, a2, b2 = route[change - 1][1], route[change][1], route[change + 1][1]
    assert a in right and a2 == left[right.index(a)] and b2 == left[left.index(a2) + 1]
    gt = [tuple(e) for e in sample.gt_edges.tolist()]
    seq = sample.gt_node_seq.tolist()
    assert gt == [*itertools.pairwise(seq), (seq[-1], END)]
    prox = {tuple(e) for e in sample.prox_edges.tolist()}
    assert [e for e in gt if e in prox] == [(seq[change - 1], seq[change])], "only A → A2 is proximal"
    assert (seq[change - 1], seq[change + 1]) not in gt, "A → B2 was never driven"


def assert_one_out_edge_per_node(sample) -> None:
    seq, gt = sample.gt_node_seq, sample.gt_edges
    if seq.size == 0:
        assert gt.size == 0
        return
    assert np.unique(seq).size == seq.size, "a node visited twice"
    assert np.unique(gt[:, 0]).size == gt.shape[0], f"a node with two ground-truth out-edges: {gt.tolist()}"
    assert set(gt[:, 0].tolist()) <= set(seq.tolist())
    assert gt[-1].tolist() == [seq[-1], END] and (gt[:-1, 1] >= 0).all()
    edges = {tuple(e) for e in np.concatenate([sample.succ_edges, sample.prox_edges]).tolist()}
    pairs = set(itertools.pairwise(seq.tolist()))
    assert {tuple(e) for e in gt[:-1].tolist()} == pairs & edges


def built_samples(adapter: NuScenesAdapter, splits: tuple[str, ...]) -> Iterator[SceneSample]:
    """Every sample of ``splits`` that the adapter builds (skipped targets left out)."""
    for split in splits:
        for tok in adapter.split_tokens(split):
            try:
                yield adapter.build(tok)[0]
            except SkipSample:
                continue


def test_every_fixture_sample_has_one_ground_truth_out_edge_per_node(adapter):
    built = 0
    for sample in built_samples(adapter, ("mini_train", "mini_val")):
        assert_one_out_edge_per_node(sample)
        built += 1
    assert built > 100


@pytest.mark.slow
def test_every_sumo_town_tiny_sample_has_one_ground_truth_out_edge_per_node(sumo_tiny):
    adapter = NuScenesAdapter(sumo_tiny, "v1.0-trainval")
    built = starts = 0
    for sample in built_samples(adapter, ("train", "train_val", "val")):
        assert_one_out_edge_per_node(sample)
        built += 1
        starts += sample.gt_node_seq.size > 0 and sample.gt_node_seq[0] in sample.start_nodes
    assert built > 50 and starts / built > 0.95


def line_node(x: float, y0: float, y1: float) -> np.ndarray:
    """Poses (x, y, yaw) every metre from y0 to y1 heading +y."""
    ys = np.arange(y0, y1 + 1e-9, 1.0)
    return np.stack([np.full_like(ys, x), ys, np.full_like(ys, math.pi / 2)], axis=1)


def test_a_lane_change_undone_erases_the_loop():
    # A (x = 0) and A2 (x = 3.5) side by side, B after A; the path swerves into A2 and back, then on to B
    poses = np.concatenate([line_node(0.0, -5, 20), line_node(3.5, -5, 20), line_node(0.0, 21, 40)])
    node_of_pose = np.repeat([0, 1, 2], [26, 26, 20])
    succ, prox = np.array([[0, 2]]), np.array([[0, 1], [1, 0]])
    ys = np.arange(1, 13) * 3.0
    xs = np.interp(ys, [0, 3, 12, 15, 24, 40], [0, 0, 3.5, 3.5, 0, 0])
    seq, gt = _ground_truth_traversal(np.stack([xs, ys], 1), poses, node_of_pose, succ, prox, SceneConfig())
    assert seq.tolist() == [0, 2] and gt.tolist() == [[0, 2], [2, END]]
    # the pose-distance option (the reference's) agrees here
    cfg = SceneConfig(traversal_distance="pose")
    assert _ground_truth_traversal(np.stack([xs, ys], 1), poses, node_of_pose, succ, prox, cfg)[
        0
    ].tolist() == [0, 2]


def test_a_jump_without_an_edge_is_followed_but_not_supervised():
    poses = np.concatenate([line_node(0.0, -5, 10), line_node(0.0, 14, 40)])
    node_of_pose = np.repeat([0, 1], [16, 27])
    future = np.stack([np.zeros(12), np.arange(1, 13) * 3.0], 1)
    no_edges = np.zeros((0, 2), np.int64)
    seq, gt = _ground_truth_traversal(future, poses, node_of_pose, no_edges, no_edges, SceneConfig())
    assert seq.tolist() == [0, 1] and gt.tolist() == [[1, END]]


def test_start_nodes_are_under_the_target(adapter):
    sample, _ = adapter.build(token("braker", 6))
    offsets = sample.node_offsets()
    for n in sample.start_nodes:
        poses = sample.node_poses[offsets[n] : offsets[n + 1]]
        assert np.linalg.norm(poses[:, :2], axis=1).min() <= 3.0


def test_agents_outside_the_extent_are_dropped_and_missing_steps_masked(fixture_root):
    # the straight car enters at frame 10, 40 m behind the braker: a long rear extent sees it
    adapter = NuScenesAdapter(fixture_root, fx.VERSION, SceneConfig(extent=(-50.0, 50.0, -60.0, 80.0)))
    sample, _ = adapter.build(token("braker", 12))
    assert sample.num_agents >= 3
    x0, x1, y0, y1 = adapter.scene.extent
    cur = sample.agent_hist[:, -1, :2]
    assert ((cur[:, 0] >= x0) & (cur[:, 0] <= x1) & (cur[:, 1] >= y0) & (cur[:, 1] <= y1)).all()
    late = ~sample.agent_hist_mask.all(axis=1)
    assert late.any(), "the straight car entered 1 s ago and must have masked steps"
    assert not sample.agent_hist[~sample.agent_hist_mask].any(), "masked steps must be zero"
    peds = sample.agent_hist[:, -1, 5] == 1.0
    assert peds.sum() == 1


def test_agent_node_pairs_respect_the_distance(adapter):
    sample, _ = adapter.build(token("braker", 12))
    offsets = sample.node_offsets()
    pairs = {tuple(p) for p in sample.agent_node_pairs.tolist()}
    for n in range(sample.num_nodes):
        poses = sample.node_poses[offsets[n] : offsets[n + 1], :2]
        for a in range(sample.num_agents):
            d = np.linalg.norm(poses - sample.agent_hist[a, -1, :2], axis=1).min()
            assert ((n, a) in pairs) == (d <= adapter.scene.agent_node_dist)


def test_a_target_with_one_annotation_gets_masked_history(adapter):
    sample, notes = adapter.build(token("straight", 10))  # its first annotation
    assert sample.target_hist_mask.tolist() == [False] * 4 + [True]
    assert not sample.target_hist[:-1].any() and (sample.target_hist[-1, 2:] == 0).all()
    assert notes["no_history"] == 1 and notes["target_states"] == 1
    assert notes["target_motion_filled_track_start"] == 1  # the devkit has no speed for it
    sample.validate()


def test_motion_notes_tell_a_broken_dataroot_from_a_clean_one(fixture_root, tmp_path):
    """Track starts are normal; a NaN pose in the tables shows up as its own count, naming the agents."""
    tokens = [token("braker", 6), token("braker", 12)]
    clean = NuScenesAdapter(fixture_root, fx.VERSION)
    clean_notes = sum((clean.build(t)[1] for t in tokens), Counter())
    assert clean_notes["target_states"] == 10 and clean_notes["agent_states"] > 0  # full histories
    assert not any("time_gap" in k or "non_finite" in k for k in clean_notes)

    broken_root = tmp_path / "nuscenes"
    shutil.copytree(fixture_root, broken_root)
    table = broken_root / fx.VERSION / "sample_annotation.json"
    anns = json.loads(table.read_text())
    instance, sample = tokens[0].split("_")
    hit = next(a for a in anns if a["instance_token"] == instance and a["sample_token"] == sample)
    past = next(a for a in anns if a["token"] == hit["prev"])
    past["translation"][0] = float("nan")  # one bad pose, two steps of the target's history
    table.write_text(json.dumps(anns))
    broken = NuScenesAdapter(broken_root, fx.VERSION)
    notes = sum((broken.build(t)[1] for t in tokens), Counter())
    assert notes["target_motion_filled_non_finite"] == 2  # its own step and the one after it
    assert notes["target_states"] == clean_notes["target_states"]


def test_skips_name_their_reason(adapter, fixture_root):
    with pytest.raises(SkipSample) as info:
        adapter.build(token("braker", fx.NUM_SAMPLES - 3))
    assert info.value.reason == "short_future"
    with pytest.raises(SkipSample) as info:
        adapter.build("deadbeef_cafebabe")
    assert info.value.reason == "no_annotation"
    behind = NuScenesAdapter(fixture_root, fx.VERSION, SceneConfig(extent=(60.0, 80.0, -20.0, -10.0)))
    with pytest.raises(SkipSample) as info:
        behind.build(token("braker", 6))
    assert info.value.reason == "no_lane"


def test_bad_dataroots_get_clear_errors(tmp_path, fixture_root):
    with pytest.raises(DatarootError, match="does not exist"):
        NuScenesAdapter(tmp_path / "nowhere", "v1.0-mini")
    with pytest.raises(DatarootError, match="no version folder"):
        NuScenesAdapter(fixture_root, "v1.0-trainval")
    broken = tmp_path / "broken"
    shutil.copytree(fixture_root, broken)
    (broken / fx.VERSION / "sample_annotation.json").unlink()
    with pytest.raises(DatarootError, match=r"sample_annotation\.json"):
        NuScenesAdapter(broken, fx.VERSION)
    (broken / fx.VERSION / "sample_annotation.json").write_text(
        (fixture_root / fx.VERSION / "sample_annotation.json").read_text()
    )
    (broken / "maps" / "expansion" / f"{fx.MAP_NAME}.json").unlink()
    no_map = NuScenesAdapter(broken, fx.VERSION)
    with pytest.raises(DatarootError, match="map expansion file"):
        no_map.build(token("braker", 6))
    with pytest.raises(DatarootError, match="unknown split"):
        no_map.split_tokens("test")
    (broken / "maps" / "prediction" / "prediction_scenes.json").unlink()
    with pytest.raises(DatarootError, match=r"prediction_scenes\.json"):
        no_map.split_tokens("mini_train")


def _fan_out_graph(proximal_yaw_of: str):
    """One lane into a junction and three connectors out of its end: left, straight, right (quarter
    circles of radius 12 and a 19 m straight), plus a parallel lane 3.2 m to its right (a lane change)."""
    from predzoo.data.lane_graph import MapLaneGraph, centerline_poses

    arc = np.linspace(0.0, np.pi / 2, 20)
    lanes = {
        "in": np.stack([np.zeros(21), np.linspace(-20.0, 0.0, 21)], 1),
        "beside": np.stack([np.full(21, 3.2), np.linspace(-20.0, 0.0, 21)], 1),
        "left": np.stack([-12.0 + 12.0 * np.cos(arc), 12.0 * np.sin(arc)], 1),
        "straight": np.stack([np.zeros(20), np.linspace(0.0, 19.0, 20)], 1),
        "right": np.stack([12.0 - 12.0 * np.cos(arc), 12.0 * np.sin(arc)], 1),
    }
    succ = {"in": ["left", "straight", "right"]}
    config = SceneConfig(proximal_yaw_of=proximal_yaw_of)
    graph = MapLaneGraph.from_centerlines(
        "fan", {k: centerline_poses(v) for k, v in lanes.items()}, succ, [], [], config
    )
    lane_of = {int(n): graph.lane_tokens[graph.lane_of_node[n]] for n in range(len(graph.lane_of_node))}
    return {(lane_of[u], lane_of[v]) for u, v in graph.prox.tolist()}


def test_proximal_edges_compare_node_directions_so_diverging_connectors_stay_apart():
    # paper §3: "their directions of motion are within a yaw threshold" keeps junction lanes apart
    by_node = _fan_out_graph("node")
    assert ("in", "beside") in by_node and ("beside", "in") in by_node  # the lane change stays
    assert not {("left", "right"), ("left", "straight"), ("straight", "right")} & by_node
    # the pose-by-pose test of the caches before schema 3 joins the connectors through their common first poses
    by_pose = _fan_out_graph("pose")
    assert ("in", "beside") in by_pose and {("left", "straight"), ("straight", "right")} <= by_pose
    with pytest.raises(ValueError, match="proximal_yaw_of"):
        SceneConfig(proximal_yaw_of="lane")


def test_a_node_at_the_edge_of_the_extent_is_kept_whole_or_cut_by_the_crop_setting(adapter, graph):
    from predzoo.data.scene import AgentFrame, crop_graph

    frame = AgentFrame(np.array([600.0, 440.0]), math.pi / 2)  # the far edge (y = 80) cuts the approaches
    whole = crop_graph(graph, frame, SceneConfig())
    cut = crop_graph(graph, frame, SceneConfig(crop="pose"))
    np.testing.assert_array_equal(whole[2], cut[2])  # same nodes, same edges
    assert whole[1].sum() > cut[1].sum()  # but whole nodes keep their poses beyond the edge
    far = SceneConfig().extent[3]
    assert whole[0][:, 1].max() > far + 5 and cut[0][:, 1].max() <= far + 1e-9
    lengths = np.diff(graph.offsets)
    assert set(whole[1].tolist()) <= set(lengths.tolist())  # every kept node has all its poses
    with pytest.raises(ValueError, match="crop"):
        SceneConfig(crop="box")
