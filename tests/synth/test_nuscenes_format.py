"""The nuScenes-format writer and the fixture, read back through the official nuscenes-devkit."""

from __future__ import annotations

import itertools
import json
import re
from pathlib import Path

import numpy as np
import pytest
import shapely
from nuscenes import NuScenes
from nuscenes.eval.common.utils import quaternion_yaw
from nuscenes.eval.prediction.splits import get_prediction_challenge_split
from nuscenes.map_expansion.arcline_path_utils import discretize_lane, length_of_lane
from nuscenes.map_expansion.map_api import NuScenesMap
from nuscenes.prediction import PredictHelper
from nuscenes.prediction.input_representation.static_layers import StaticLayerRasterizer, load_all_maps
from pyquaternion import Quaternion

from predzoo.synth import fixture as fx
from predzoo.synth import nuscenes_format as nw

HEX32 = re.compile(r"^[0-9a-f]{32}$")


@pytest.fixture(scope="session")
def dataroot(tmp_path_factory: pytest.TempPathFactory) -> Path:
    return fx.write_fixture(tmp_path_factory.mktemp("fixture") / "nuscenes")


@pytest.fixture(scope="session")
def nusc(dataroot: Path) -> NuScenes:
    return NuScenes(fx.VERSION, str(dataroot), verbose=False)


@pytest.fixture(scope="session")
def helper(nusc: NuScenes) -> PredictHelper:
    return PredictHelper(nusc)


@pytest.fixture(scope="session")
def nusc_map(dataroot: Path) -> NuScenesMap:
    return NuScenesMap(str(dataroot), fx.MAP_NAME)


@pytest.fixture(scope="session")
def tokens() -> fx.FixtureTokens:
    return fx.fixture_tokens()


@pytest.fixture(scope="session")
def scenes() -> dict[str, nw.SceneRecord]:
    return {s.name: s for s in fx.fixture_scenes()}


def _chain(nusc: NuScenes, table: str, first: str) -> list[dict]:
    records, token = [], first
    while token:
        records.append(nusc.get(table, token))
        token = records[-1]["next"]
    return records


def _track(scenes: dict[str, nw.SceneRecord], scene: str, key: str) -> nw.AgentTrack:
    return next(a for a in scenes[scene].agents if a.key == key)


# ------------------------------------------------------------------------------------------- tables


def test_scenes_samples_and_logs_link_up(nusc: NuScenes, tokens: fx.FixtureTokens) -> None:
    assert sorted(s["name"] for s in nusc.scene) == sorted(fx.SCENE_NAMES)
    for scene in nusc.scene:
        samples = _chain(nusc, "sample", scene["first_sample_token"])
        assert len(samples) == scene["nbr_samples"] == fx.NUM_SAMPLES
        assert samples[-1]["token"] == scene["last_sample_token"]
        assert [s["token"] for s in samples] == tokens.samples[scene["name"]]
        assert all(s["scene_token"] == scene["token"] for s in samples)
        assert all(b["prev"] == a["token"] for a, b in itertools.pairwise(samples))
        assert set(np.diff([s["timestamp"] for s in samples]).tolist()) == {fx.SAMPLE_PERIOD_US}
        log = nusc.get("log", scene["log_token"])
        assert log["location"] == fx.MAP_NAME
        assert nusc.get("map", log["map_token"])["category"] == "semantic_prior"


def test_instances_annotations_match_the_tracks(
    nusc: NuScenes, tokens: fx.FixtureTokens, scenes: dict[str, nw.SceneRecord]
) -> None:
    assert len(nusc.instance) == len(fx.SCENE_NAMES) * len(fx.AGENTS)
    for (scene, key), inst_token in tokens.instances.items():
        inst = nusc.get("instance", inst_token)
        track = _track(scenes, scene, key)
        anns = _chain(nusc, "sample_annotation", inst["first_annotation_token"])
        assert len(anns) == inst["nbr_annotations"] == len(track.poses)
        assert anns[-1]["token"] == inst["last_annotation_token"]
        assert nusc.get("category", inst["category_token"])["name"] == fx.AGENT_CATEGORIES[key]
        sample_tokens = tokens.samples[scene][track.first_frame : track.first_frame + len(track.poses)]
        assert [a["sample_token"] for a in anns] == sample_tokens
        xyz = np.array([a["translation"] for a in anns])
        np.testing.assert_allclose(xyz[:, :2], track.poses[:, :2], atol=1e-5)
        np.testing.assert_allclose(xyz[:, 2], track.size[2] / 2)
        yaw = np.array([quaternion_yaw(Quaternion(a["rotation"])) for a in anns])
        np.testing.assert_allclose(np.angle(np.exp(1j * (yaw - track.poses[:, 2]))), 0.0, atol=1e-6)
        assert all(a["size"] == list(track.size) for a in anns)  # width, length, height
        assert all(a["num_lidar_pts"] > 0 and a["num_radar_pts"] > 0 for a in anns)
        assert all(a["instance_token"] == inst_token for a in anns)
        assert all(nusc.get("visibility", a["visibility_token"])["level"] == "v80-100" for a in anns)


def test_attributes_follow_motion(nusc: NuScenes, tokens: fx.FixtureTokens) -> None:
    scene = fx.SCENE_NAMES[0]
    braker = nusc.get("instance", tokens.instances[(scene, "braker")])
    names = [
        [nusc.get("attribute", t)["name"] for t in a["attribute_tokens"]]
        for a in _chain(nusc, "sample_annotation", braker["first_annotation_token"])
    ]
    assert names[0] == ["vehicle.moving"] and names[-1] == ["vehicle.stopped"]
    ped = nusc.get("instance", tokens.instances[(scene, "pedestrian")])
    first = nusc.get("sample_annotation", ped["first_annotation_token"])
    assert [nusc.get("attribute", t)["name"] for t in first["attribute_tokens"]] == ["pedestrian.standing"]


def test_ego_poses_through_lidar_sample_data(nusc: NuScenes, scenes: dict[str, nw.SceneRecord]) -> None:
    for scene in nusc.scene:
        samples = _chain(nusc, "sample", scene["first_sample_token"])
        poses = [
            nusc.get("ego_pose", nusc.get("sample_data", s["data"]["LIDAR_TOP"])["ego_pose_token"])
            for s in samples
        ]
        ego = scenes[scene["name"]].ego_poses
        np.testing.assert_allclose([p["translation"][:2] for p in poses], ego[:, :2], atol=1e-5)
        assert [p["timestamp"] for p in poses] == [s["timestamp"] for s in samples]


def test_tokens_are_hex_digests(dataroot: Path) -> None:
    for path in (dataroot / fx.VERSION).glob("*.json"):
        for record in json.loads(path.read_text()):
            for name, value in record.items():
                if name in ("token", "prev", "next") or name.endswith("_token"):
                    values = [value]
                elif name.endswith("_tokens"):
                    values = value
                else:
                    continue
                for v in values:
                    if path.stem == "visibility" or name == "visibility_token":
                        assert v in {"1", "2", "3", "4"}  # the real nuScenes visibility tokens
                    else:
                        assert v == "" or HEX32.match(v), (path.name, name, v)


# -------------------------------------------------------------------------------------- prediction


def test_predict_helper_shapes_and_left_turn(helper: PredictHelper, tokens: fx.FixtureTokens) -> None:
    scene = fx.SCENE_NAMES[0]
    inst = tokens.instances[(scene, "left_turner")]
    sample = tokens.samples[scene][fx.LEFT_TURN_FRAME]
    past = helper.get_past_for_agent(inst, sample, seconds=2, in_agent_frame=True)
    future = helper.get_future_for_agent(inst, sample, seconds=6, in_agent_frame=True)
    assert past.shape == (4, 2) and future.shape == (12, 2)
    assert (past[:, 1] < 0).all() and np.abs(past[:, 0]).max() < 1e-6  # straight behind it
    assert future[-1, 0] < -5.0 and future[-1, 1] > 10.0  # ends well to its left (−x), ahead
    assert helper.get_velocity_for_agent(inst, sample) > 4.0


def test_predict_helper_other_manoeuvres(helper: PredictHelper, tokens: fx.FixtureTokens) -> None:
    scene = fx.SCENE_NAMES[1]
    sample = tokens.samples[scene]
    lane_change = helper.get_future_for_agent(
        tokens.instances[(scene, "lane_changer")], sample[fx.LANE_CHANGE_FRAME], 6, True
    )
    np.testing.assert_allclose(lane_change[-1, 0], -(fx.X_RIGHT - fx.X_LEFT), atol=1e-3)
    right = helper.get_future_for_agent(tokens.instances[(scene, "right_turner")], sample[1], 6, True)
    assert right[-1, 0] > 5.0
    braker = helper.get_future_for_agent(tokens.instances[(scene, "braker")], sample[8], 6, True)
    start = helper.get_sample_annotation(tokens.instances[(scene, "braker")], sample[8])["translation"][1]
    np.testing.assert_allclose(braker[-1], [0.0, fx.BRAKER_STOP_Y - start], atol=1e-3)


def test_challenge_splits(dataroot: Path, nusc: NuScenes, helper: PredictHelper) -> None:
    train = get_prediction_challenge_split("mini_train", str(dataroot))
    val = get_prediction_challenge_split("mini_val", str(dataroot))
    assert train and val and not set(train) & set(val)
    for split, items in (("mini_train", train), ("mini_val", val)):
        scene_name = fx.SCENE_SPLITS[split]
        for item in items:
            inst_token, sample_token = item.split("_")
            inst = nusc.get("instance", inst_token)
            assert nusc.get("category", inst["category_token"])["name"].startswith("vehicle.")
            sample = nusc.get("sample", sample_token)
            assert nusc.get("scene", sample["scene_token"])["name"] == scene_name
            assert helper.get_future_for_agent(inst_token, sample_token, 6, False).shape == (12, 2)
            assert helper.get_past_for_agent(inst_token, sample_token, 2, False).shape[0] >= 1


def test_default_targets_skip_stopped_pedestrians_and_short_futures(
    scenes: dict[str, nw.SceneRecord],
) -> None:
    scene = scenes[fx.SCENE_NAMES[0]]
    targets = nw.default_prediction_targets(scene)
    keys = {k for k, _ in targets}
    assert "pedestrian" not in keys
    assert {"left_turner", "right_turner", "lane_changer", "braker", "straight"} <= keys
    braker = _track(scenes, scene.name, "braker")
    speed = np.hypot(*np.diff(braker.poses[:, :2], axis=0).T) / 0.5
    stopped = int(np.argmax(speed < 1e-9)) + 1  # the first frame at rest
    braker_frames = [f for k, f in targets if k == "braker"]
    assert braker_frames and max(braker_frames) < stopped
    for key, frame in targets:
        track = _track(scenes, scene.name, key)
        assert track.first_frame + 1 <= frame <= track.first_frame + len(track.poses) - 13
    assert [f for _, f in targets] == sorted(f for _, f in targets)
    assert len(nw.default_prediction_targets(scene, future_frames=30)) < len(targets)


def test_explicit_prediction_targets(tmp_path: Path) -> None:
    scene = fx.fixture_scenes()[0]
    root = tmp_path / "root"
    nw.write_dataroot(root, "v1.0-mini", [fx.fixture_map()], [scene], {scene.name: [("pedestrian", 10)]})
    written = json.loads((root / "maps" / "prediction" / "prediction_scenes.json").read_text())
    assert written == {
        scene.name: [f"{nw.instance_token(scene.name, 'pedestrian')}_{nw.sample_token(scene.name, 10)}"]
    }
    with pytest.raises(ValueError, match="duplicate prediction target"):
        nw.write_dataroot(
            tmp_path / "other", "v1.0-mini", [fx.fixture_map()], [scene], {scene.name: [("braker", 3)] * 2}
        )
    with pytest.raises(ValueError, match="no annotation"):
        nw.write_dataroot(
            tmp_path / "other", "v1.0-mini", [fx.fixture_map()], [scene], {scene.name: [("straight", 0)]}
        )


def test_challenge_scene_names() -> None:
    assert nw.challenge_scene_names("mini_val", 2) == ["scene-0103", "scene-0916"]
    train = nw.challenge_scene_names("train", 500)
    train_val = nw.challenge_scene_names("train_val", 200)
    assert not set(train) & set(train_val)
    assert nw.challenge_scene_names("val", 3) == nw.challenge_scene_names("val", 150)[:3]
    with pytest.raises(ValueError, match=r"'train_val' has 200 scenes"):
        nw.challenge_scene_names("train_val", 201)
    with pytest.raises(ValueError, match="'test'"):
        nw.challenge_scene_names("test", 1)


def test_challenge_scene_names_are_picked_by_the_devkit(tmp_path: Path) -> None:
    """Scenes named by challenge_scene_names("train"/"val") land in those devkit splits and no other."""
    base = fx.fixture_scenes()[0]
    names = {"train": nw.challenge_scene_names("train", 1)[0], "val": nw.challenge_scene_names("val", 1)[0]}
    scenes = [
        nw.SceneRecord(n, base.map_name, base.timestamps_us, base.ego_poses, base.agents)
        for n in names.values()
    ]
    nw.write_dataroot(tmp_path / "root", "v1.0-trainval", [fx.fixture_map()], scenes)
    train = get_prediction_challenge_split("train", str(tmp_path / "root"))
    val = get_prediction_challenge_split("val", str(tmp_path / "root"))
    assert train and val
    assert {t.split("_")[1] for t in train} <= {
        nw.sample_token(names["train"], i) for i in range(fx.NUM_SAMPLES)
    }
    assert {t.split("_")[1] for t in val} <= {nw.sample_token(names["val"], i) for i in range(fx.NUM_SAMPLES)}
    assert get_prediction_challenge_split("train_val", str(tmp_path / "root")) == []


# --------------------------------------------------------------------------------------------- map


def test_lane_counts_and_connectivity(nusc_map: NuScenesMap, tokens: fx.FixtureTokens) -> None:
    assert {r["token"] for r in nusc_map.lane} == {tokens.lanes[k] for k in fx.LANE_KEYS}
    assert {r["token"] for r in nusc_map.lane_connector} == {tokens.lanes[k] for k in fx.CONNECTOR_KEYS}
    assert set(nusc_map.connectivity) == set(tokens.lanes.values()) == set(nusc_map.arcline_path_3)
    for key, token in tokens.lanes.items():
        assert nusc_map.get_outgoing_lane_ids(token) == [tokens.lanes[k] for k in fx.OUTGOING[key]]
        assert nusc_map.get_incoming_lane_ids(token) == [tokens.lanes[k] for k in fx.INCOMING[key]]
    assert set(fx.CONNECTORS.values()) == set(fx.CONNECTOR_KEYS)


def test_discretize_lanes_reproduces_centrelines(nusc_map: NuScenesMap, tokens: fx.FixtureTokens) -> None:
    poses = nusc_map.discretize_lanes(list(tokens.lanes.values()), 1.0)
    for key, token in tokens.lanes.items():
        centre = fx.LANES[key]
        got = np.array(poses[token])
        line = shapely.LineString(centre)
        assert max(line.distance(shapely.Point(p)) for p in got[:, :2]) < 0.01
        nearest = np.hypot(*(centre[:, None, :] - got[None, :, :2]).transpose(2, 0, 1)).min(axis=1)
        assert nearest.max() < 0.01  # every centreline point is reproduced
        np.testing.assert_allclose(got[0, :2], centre[0], atol=0.01)
        np.testing.assert_allclose(got[-1, :2], centre[-1], atol=0.01)
        steps = np.hypot(*np.diff(got[:, :2], axis=0).T)
        assert steps.max() <= 1.0 + 1e-6
        assert abs(length_of_lane(nusc_map.arcline_path_3[token]) - fx.LANE_LENGTHS[key]) < 0.01
        direction = np.diff(centre, axis=0)
        start_yaw = np.arctan2(direction[0, 1], direction[0, 0])
        assert abs(np.angle(np.exp(1j * (got[0, 2] - start_yaw)))) < 1e-6
    assert fx.LANE_LENGTHS["approach_left"] == pytest.approx(60.0)
    assert fx.LANE_LENGTHS["conn_left"] == pytest.approx(np.pi / 2 * fx.LEFT_RADIUS, rel=1e-3)
    straight = discretize_lane(nusc_map.arcline_path_3[tokens.lanes["approach_right"]], 1.0)
    assert len(straight) == 61  # one piece: no duplicated joins on a two-point centreline


def test_stop_line_and_crosswalk_where_the_constants_say(
    nusc_map: NuScenesMap, tokens: fx.FixtureTokens
) -> None:
    stop = nusc_map.get("stop_line", tokens.stop_line)
    crossing = nusc_map.get("ped_crossing", tokens.ped_crossing)
    for record, expected in ((stop, fx.STOP_LINE), (crossing, fx.CROSSWALK)):
        got = nusc_map.extract_polygon(record["polygon_token"])
        assert got.symmetric_difference(shapely.Polygon(expected)).area < 1e-6
    assert stop["stop_line_type"] == "PED_CROSSING"
    assert [c["token"] for c in stop["cue"]] == [tokens.ped_crossing]
    on_crossing = nusc_map.layers_on_point(600.0, 556.5)
    assert on_crossing["ped_crossing"] == tokens.ped_crossing and on_crossing["stop_line"] == ""
    assert nusc_map.layers_on_point(fx.X_RIGHT, 552.0)["stop_line"] == tokens.stop_line
    assert nusc_map.layers_on_point(605.5, 530.0)["walkway"] == tokens.walkways[1]
    assert nusc_map.layers_on_point(fx.X_LEFT, 530.0)["lane"] == tokens.lanes["approach_left"]


def test_every_lane_pose_is_on_the_drivable_area(nusc_map: NuScenesMap, tokens: fx.FixtureTokens) -> None:
    poses = nusc_map.discretize_lanes(list(tokens.lanes.values()), 1.0)
    for points in poses.values():
        for x, y, _ in points:
            assert nusc_map.layers_on_point(x, y, ["drivable_area"])["drivable_area"] == tokens.drivable_area
    assert nusc_map.layers_on_point(620.0, 530.0, ["drivable_area"])["drivable_area"] == ""


def test_records_in_patch_and_closest_lane(nusc_map: NuScenesMap, tokens: fx.FixtureTokens) -> None:
    junction = nusc_map.get_records_in_patch((588.0, 561.0, 608.0, 564.0), ["lane", "lane_connector"])
    assert junction["lane"] == [] and set(junction["lane_connector"]) == {
        tokens.lanes[k] for k in fx.CONNECTOR_KEYS
    }
    approach = nusc_map.get_records_in_patch((590.0, 540.0, 610.0, 545.0), mode="intersect")
    assert set(approach["lane"]) == {tokens.lanes["approach_left"], tokens.lanes["approach_right"]}
    assert approach["stop_line"] == [] and set(approach["walkway"]) == set(tokens.walkways)
    assert nusc_map.get_closest_lane(fx.X_RIGHT + 0.4, 530.0) == tokens.lanes["approach_right"]
    assert nusc_map.get_closest_lane(560.0, fx.Y_EXIT_LEFT) == tokens.lanes["exit_left"]


def test_all_four_locations_load(helper: PredictHelper) -> None:
    """The devkit's OffRoadRate and StaticLayerRasterizer open every location's map, used or not."""
    maps = load_all_maps(helper)
    assert set(maps) == set(nw.MAP_SIZES)
    assert all(not m.lane for name, m in maps.items() if name != fx.MAP_NAME)
    assert maps[fx.MAP_NAME].canvas_edge == list(nw.MAP_SIZES[fx.MAP_NAME])


def test_devkit_rasterizer_draws_the_fixture(helper: PredictHelper, tokens: fx.FixtureTokens) -> None:
    layers = StaticLayerRasterizer(helper, layer_names=["drivable_area"], colors=[(255, 255, 255)])
    scene = fx.SCENE_NAMES[0]
    image = layers.make_representation(tokens.instances[(scene, "left_turner")], tokens.samples[scene][0])
    # 0.1 m/pixel, the agent at row 400 / column 250 heading up (lane centrelines are drawn on top in
    # heading colours). 10 m ahead the approach spans 1.75 m to its left and 5.25 m to its right.
    row = image[300, :, 0]
    drivable = np.flatnonzero(row)
    assert abs(drivable.min() - (250 - 17.5)) <= 1.5 and abs(drivable.max() - (250 + 52.5)) <= 1.5
    assert row[265] == 255


def test_basemap_is_georeferenced(nusc: NuScenes) -> None:
    mask = nusc.map[0]["mask"]
    on = mask.is_on_mask(
        np.array([fx.X_LEFT, fx.X_RIGHT, 600.0, 560.0]), np.array([530.0, 530.0, 600.0, 569.0])
    )
    off = mask.is_on_mask(np.array([610.0, 580.0, 1500.0]), np.array([530.0, 530.0, 1500.0]))
    assert on.all() and not off.any()


# ---------------------------------------------------------------------------------------- fixture


def test_fixture_motion_is_plausible(scenes: dict[str, nw.SceneRecord]) -> None:
    for scene in scenes.values():
        for track in scene.agents:
            xy = track.poses[:, :2]
            velocity = np.diff(xy, axis=0) / 0.5
            speed = np.hypot(*velocity.T)
            limit = 2.0 if track.category.startswith("human.") else 8.0
            assert speed.max() <= limit
            assert np.abs(np.diff(speed) / 0.5).max() < 3.0, track.key  # no jumps in speed
            moving = speed > 0.5
            heading = np.arctan2(velocity[:, 1], velocity[:, 0])
            mid_yaw = track.poses[:-1, 2] + 0.5 * np.angle(np.exp(1j * np.diff(track.poses[:, 2])))
            assert np.abs(np.angle(np.exp(1j * (heading - mid_yaw))))[moving].max() < 0.1, track.key
        _assert_no_overlaps(scene)


def _assert_no_overlaps(scene: nw.SceneRecord) -> None:
    def box(x: float, y: float, yaw: float, width: float, length: float) -> shapely.Polygon:
        corners = np.array([[1, 1], [-1, 1], [-1, -1], [1, -1]]) * [length / 2, width / 2]
        rot = np.array([[np.cos(yaw), -np.sin(yaw)], [np.sin(yaw), np.cos(yaw)]])
        return shapely.Polygon(corners @ rot.T + [x, y])

    for frame in range(fx.NUM_SAMPLES):
        boxes = [box(*scene.ego_poses[frame], fx.CAR_SIZE[0], fx.CAR_SIZE[1])]
        for track in scene.agents:
            i = frame - track.first_frame
            if 0 <= i < len(track.poses):
                boxes.append(box(*track.poses[i], track.size[0], track.size[1]))
        for i, a in enumerate(boxes):
            for b in boxes[i + 1 :]:
                assert a.distance(b) > 1.0, frame


def test_fixture_manoeuvres(scenes: dict[str, nw.SceneRecord]) -> None:
    scene = fx.SCENE_NAMES[0]
    for key, route in fx.AGENT_ROUTES.items():
        if key == "lane_changer":
            continue
        line = shapely.LineString(np.concatenate([fx.LANES[k] for k in route]))
        poses = _track(scenes, scene, key).poses
        assert max(line.distance(shapely.Point(p)) for p in poses[:, :2]) < 0.01, key
    braker = _track(scenes, scene, "braker").poses
    assert (
        braker[-1, 1] == pytest.approx(fx.BRAKER_STOP_Y)
        and braker[-1, 1] + fx.CAR_SIZE[1] / 2 < fx.STOP_LINE_Y
    )
    assert np.allclose(braker[-5:, :2], braker[-1, :2])  # at rest for the last 2 s
    changer = _track(scenes, scene, "lane_changer").poses
    assert changer[0, 0] == pytest.approx(fx.X_RIGHT) and changer[-1, 0] == pytest.approx(fx.X_LEFT)
    between = (changer[:, 0] < fx.X_RIGHT - 1e-6) & (changer[:, 0] > fx.X_LEFT + 1e-6)
    assert 5 <= between.sum() <= 7  # the lateral move takes about 3 s at 2 Hz
    left = _track(scenes, scene, "left_turner").poses
    assert left[0, 2] == pytest.approx(np.pi / 2) and abs(abs(left[-1, 2]) - np.pi) < 1e-6
    ped = _track(scenes, scene, "pedestrian").poses
    crossing = shapely.Polygon(fx.CROSSWALK)
    assert any(crossing.contains(shapely.Point(p)) for p in ped[:, :2])
    assert ped[0, 0] > 603.5 and ped[-1, 0] < 596.5  # from the east walkway to the west one


def test_fixture_geometry_constants() -> None:
    np.testing.assert_allclose(fx.LANES["approach_left"][:, 0], fx.X_RIGHT - fx.LANE_WIDTH)
    for connector, exit_lane in (("conn_left", "exit_left"), ("conn_straight", "exit_straight")):
        np.testing.assert_allclose(fx.LANES[connector][0], fx.LANES["approach_left"][-1])
        np.testing.assert_allclose(fx.LANES[connector][-1], fx.LANES[exit_lane][0])
    np.testing.assert_allclose(fx.LANES["conn_right"][0], fx.LANES["approach_right"][-1])
    np.testing.assert_allclose(fx.LANES["conn_right"][-1], fx.LANES["exit_right"][0])
    assert np.diff(fx.LANES["exit_left"][:, 0])[0] < 0 and np.diff(fx.LANES["exit_right"][:, 0])[0] > 0
    assert all(
        fx.LANE_LENGTHS[k] == pytest.approx(40.0) for k in ("exit_left", "exit_straight", "exit_right")
    )


# -------------------------------------------------------------------------------- determinism, errors


def test_writing_twice_is_byte_identical(dataroot: Path, tmp_path: Path) -> None:
    again = fx.write_fixture(tmp_path / "again")
    files = sorted(p.relative_to(dataroot) for p in dataroot.rglob("*") if p.is_file())
    assert files == sorted(p.relative_to(again) for p in again.rglob("*") if p.is_file())
    assert len(files) == 13 + 4 + 1 + 1  # tables, expansion maps (all four), basemap, prediction scenes
    for rel in files:
        assert (dataroot / rel).read_bytes() == (again / rel).read_bytes(), rel


def _lane(key: str, points: list[list[float]], **kw: object) -> nw.LaneRecord:
    return nw.LaneRecord(key, np.array(points, dtype=float), **kw)


def _write(tmp_path: Path, layers: nw.MapLayers, scenes: list[nw.SceneRecord] | None = None) -> Path:
    return nw.write_dataroot(tmp_path / "root", "v1.0-mini", [layers], scenes or [])


def test_error_bad_map_name(tmp_path: Path) -> None:
    with pytest.raises(ValueError, match="unknown map name 'boston'"):
        _write(tmp_path, nw.MapLayers("boston", [_lane("a", [[10, 10], [20, 10]])]))
    assert not (tmp_path / "root").exists()


@pytest.mark.parametrize("points", [[[-1.0, 10.0], [20.0, 10.0]], [[10.0, 10.0], [10.0, 2200.0]]])
def test_error_lane_outside_the_map_box(tmp_path: Path, points: list[list[float]]) -> None:
    with pytest.raises(ValueError, match="outside the boston-seaport map box"):
        _write(tmp_path, nw.MapLayers("boston-seaport", [_lane("a", points)]))


def test_error_agent_outside_the_map_box(tmp_path: Path) -> None:
    scene = fx.fixture_scenes()[0]
    scene.agents[0].poses = scene.agents[0].poses - [700.0, 0.0, 0.0]
    with pytest.raises(ValueError, match=r"agent 'right_turner' pose: point \(-"):
        _write(tmp_path, fx.fixture_map(), [scene])


def test_error_unknown_connectivity_key(tmp_path: Path) -> None:
    lanes = [_lane("a", [[10, 10], [20, 10]], outgoing=["b"]), _lane("c", [[20, 10], [30, 10]])]
    with pytest.raises(ValueError, match="lane 'a' has outgoing key 'b', no such lane"):
        _write(tmp_path, nw.MapLayers("boston-seaport", lanes))
    lanes = [_lane("a", [[10, 10], [20, 10]], incoming=["z"])]
    with pytest.raises(ValueError, match="incoming key 'z'"):
        _write(tmp_path, nw.MapLayers("boston-seaport", lanes))


def test_error_duplicates(tmp_path: Path) -> None:
    lanes = [_lane("a", [[10, 10], [20, 10]]), _lane("a", [[20, 10], [30, 10]])]
    with pytest.raises(ValueError, match="duplicate lane key"):
        _write(tmp_path, nw.MapLayers("boston-seaport", lanes))
    scene = fx.fixture_scenes()[0]
    scene.agents.append(scene.agents[0])
    with pytest.raises(ValueError, match="duplicate agent key"):
        _write(tmp_path, fx.fixture_map(), [scene])
    with pytest.raises(ValueError, match="duplicate scene name"):
        _write(tmp_path, fx.fixture_map(), fx.fixture_scenes()[:1] * 2)


def test_error_bad_category_and_track_length(tmp_path: Path) -> None:
    scene = fx.fixture_scenes()[0]
    scene.agents[0].category = "car"
    with pytest.raises(ValueError, match="unknown category 'car'"):
        _write(tmp_path, fx.fixture_map(), [scene])
    scene = fx.fixture_scenes()[0]
    scene.agents[0].first_frame = 30
    with pytest.raises(ValueError, match="outside the scene's 41 samples"):
        _write(tmp_path, fx.fixture_map(), [scene])


def test_existing_dataroot_is_not_overwritten(tmp_path: Path) -> None:
    (tmp_path / "root").mkdir()
    (tmp_path / "root" / "keep.txt").write_text("mine")
    with pytest.raises(FileExistsError):
        _write(tmp_path, fx.fixture_map())
    assert (tmp_path / "root" / "keep.txt").read_text() == "mine"


def test_interrupted_write_leaves_nothing(tmp_path: Path, monkeypatch: pytest.MonkeyPatch) -> None:
    def fail(*args: object) -> None:
        raise KeyboardInterrupt

    monkeypatch.setattr(nw.tables, "_write_basemap", fail)
    with pytest.raises(KeyboardInterrupt):
        _write(tmp_path, fx.fixture_map(), fx.fixture_scenes())
    assert list(tmp_path.iterdir()) == []


def test_derived_drivable_area_and_empty_target_dir(tmp_path: Path) -> None:
    """No drivable areas given: the lanes' union is written; an existing empty directory is filled."""
    (tmp_path / "root").mkdir()
    lanes = [
        _lane("a", [[10, 10], [20, 10]], outgoing=["b"]),
        _lane("b", [[20, 10], [30, 12]], kind="lane_connector"),
    ]
    _write(tmp_path, nw.MapLayers("singapore-onenorth", lanes))
    nusc_map = NuScenesMap(str(tmp_path / "root"), "singapore-onenorth")
    assert nusc_map.layers_on_point(15.0, 10.0, ["drivable_area"])["drivable_area"]
    assert not nusc_map.layers_on_point(15.0, 13.0, ["drivable_area"])["drivable_area"]
    assert nusc_map.get_incoming_lane_ids(nw.lane_token("singapore-onenorth", "b")) == [
        nw.lane_token("singapore-onenorth", "a")
    ]
    nusc = NuScenes("v1.0-mini", str(tmp_path / "root"), verbose=False)  # loads with no scenes at all
    assert nusc.scene == [] and len(nusc.map) == 1
