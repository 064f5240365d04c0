"""The nuScenes adapter on the known-geometry fixture: lane graph, frames, traversals, bad input."""

from __future__ import annotations

import itertools
import json
import math
import shutil
from collections import Counter

import numpy as np
import pytest
from nuscenes.prediction import PredictHelper

from predzoo.config import SceneConfig
from predzoo.data import fixture as fx
from predzoo.data.nuscenes_adapter import NuScenesAdapter, SkipSample
from predzoo.errors import DatarootError
from predzoo.schema import END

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


def test_ground_truth_traversal_of_the_left_turner_runs_through_the_left_connector(adapter):
    sample, _ = adapter.build(token("left_turner", fx.LEFT_TURN_FRAME))
    graph = adapter.lane_graph(fx.MAP_NAME)
    # map the sample's nodes back to lanes by position: a node's middle pose lies on one lane only
    lanes_seen = []
    offsets = sample.node_offsets()
    origin, yaw = sample.origin[:2], sample.origin[2]
    c, s = math.cos(math.pi / 2 - yaw), math.sin(math.pi / 2 - yaw)
    for n in sample.gt_node_seq:
        local = sample.node_poses[offsets[n] + sample.node_lengths[n] // 2, :2].astype(np.float64)
        glob = np.array([[c, s], [-s, c]]) @ local + origin
        d = np.linalg.norm(graph.poses[:, :2] - glob, axis=1)
        node = np.searchsorted(graph.offsets, int(np.argmin(d)), side="right") - 1
        lanes_seen.append(graph.lane_tokens[graph.lane_of_node[node]])
    keys = {v: k for k, v in TOKENS.lanes.items()}
    route = [keys[t] for t in dict.fromkeys(lanes_seen)]
    assert route == ["approach_left", "conn_left", "exit_left"]
    # visited edges follow the sequence and the path ends in the end state
    assert sample.gt_edges[-1].tolist() == [sample.gt_node_seq[-1], END]
    succ = {tuple(e) for e in sample.succ_edges.tolist()}
    for u, v in zip(sample.gt_node_seq[:-1], sample.gt_node_seq[1:], strict=True):
        assert (u, v) in succ
        assert [u, v] in sample.gt_edges.tolist()


def test_lane_changer_traversal_uses_a_proximal_edge(adapter):
    sample, _ = adapter.build(token("lane_changer", fx.LANE_CHANGE_FRAME))
    prox = {tuple(e) for e in sample.prox_edges.tolist()}
    assert any(tuple(e) in prox for e in sample.gt_edges.tolist()), "no proximal edge visited"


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
    x0, x1, y0, y1 = adapter.config.extent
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
            assert ((n, a) in pairs) == (d <= adapter.config.agent_node_dist)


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
