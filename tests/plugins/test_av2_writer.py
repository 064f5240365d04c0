"""SUMO-town written as Argoverse 2 (``predzoo data synth --dataset av2``): read back through ``av2``'s own
loaders and the AV2 adapter, deterministic by seed, reused when complete, cropped maps that AV2 can read.
"""

from __future__ import annotations

import hashlib
import json

import numpy as np
import pytest
import shapely

pytest.importorskip("av2")

from av2.datasets.motion_forecasting.data_schema import TrackCategory
from av2.datasets.motion_forecasting.scenario_serialization import load_argoverse_scenario_parquet
from av2.map.map_api import ArgoverseStaticMap
from predzoo_plugins.datasets.av2 import AV2Adapter
from predzoo_plugins.datasets.av2.writer import (
    MIN_TRAVEL_M,
    WINDOW_STEPS,
    TownMapJson,
    _crossing_edges,
    synthesize_av2,
)

from predzoo import pipeline
from predzoo.cli import main
from predzoo.synth.nuscenes_format import LaneRecord, MapLayers
from predzoo.synth.sumo_town import STAMP

pytestmark = pytest.mark.slow  # every test here simulates or trains end to end


@pytest.fixture(scope="module")
def home(tmp_path_factory):
    """A PREDZOO_HOME holding SUMO-town tiny as AV2 where ``pipeline.sumo_town`` looks for it."""
    home = tmp_path_factory.mktemp("home")
    synthesize_av2(home / "sumo-town-tiny-seed0-av2", "tiny", 0)
    return home


@pytest.fixture(scope="module")
def root(home):
    return home / "sumo-town-tiny-seed0-av2"


def _scenario_folders(root, split):
    return sorted(p for p in (root / split).iterdir() if p.is_dir())


def test_every_split_is_written_and_stamped(root):
    stamp = json.loads((root / STAMP).read_text())
    assert stamp["format"] == "av2" and stamp["preset"] == "tiny"
    for split in ("train", "train_val", "val"):
        n = len(_scenario_folders(root, split))
        assert n > 0 and stamp["counts"][split]["scenarios"] == n


def test_scenarios_read_back_through_av2(root):
    for folder in _scenario_folders(root, "val")[:5]:
        sid = folder.name
        scenario = load_argoverse_scenario_parquet(folder / f"scenario_{sid}.parquet")
        assert scenario.scenario_id == sid
        np.testing.assert_array_equal(np.diff(scenario.timestamps_ns), 100_000_000)
        assert len(scenario.timestamps_ns) == WINDOW_STEPS
        tracks = {t.track_id: t for t in scenario.tracks}
        focal = tracks[scenario.focal_track_id]
        assert focal.category == TrackCategory.FOCAL_TRACK
        assert [s.timestep for s in focal.object_states] == list(range(WINDOW_STEPS))
        assert [s.observed for s in focal.object_states] == [t < 50 for t in range(WINDOW_STEPS)]
        xy = np.array([s.position for s in focal.object_states])
        assert np.linalg.norm(np.diff(xy, axis=0), axis=1).sum() >= MIN_TRAVEL_M
        static_map = ArgoverseStaticMap.from_json(folder / f"log_map_archive_{sid}.json")
        assert static_map.vector_lane_segments and static_map.get_scenario_vector_drivable_areas()
        # the focal car drives on the map's drivable area at the present step
        area = shapely.union_all(
            [shapely.Polygon(a.xyz[:, :2]) for a in static_map.vector_drivable_areas.values()]
        )
        assert area.buffer(1.0).contains(shapely.Point(xy[49]))


def test_the_adapter_reads_the_own_holdout_and_builds_10_hz_samples(root):
    adapter = AV2Adapter(root)
    val = _scenario_folders(root, "train_val")
    assert adapter.split_tokens("train_val") == [f"train_val/{p.name}" for p in val]
    assert len(adapter.split_tokens("train")) == len(_scenario_folders(root, "train"))
    sample, _ = adapter.build(adapter.split_tokens("val")[0])
    assert sample.target_future.shape == (60, 2)
    assert len(sample.node_lengths) > 0 and len(sample.gt_node_seq) > 0


def test_same_seed_same_scenarios(root, tmp_path):
    again = synthesize_av2(tmp_path / "again", "tiny", 0)

    def digest(r):
        h = hashlib.sha256()
        for split in ("train", "train_val", "val"):
            for folder in _scenario_folders(r, split):
                frame = load_argoverse_scenario_parquet(folder / f"scenario_{folder.name}.parquet")
                h.update(folder.name.encode())
                for t in frame.tracks:
                    h.update(np.array([s.position for s in t.object_states]).tobytes())
                h.update((folder / f"log_map_archive_{folder.name}.json").read_bytes())
        return h.hexdigest()

    assert digest(again) == digest(root)


def test_a_complete_dataroot_is_reused(root):
    before = (root / STAMP).stat().st_mtime_ns
    assert synthesize_av2(root, "tiny", 0) == root
    assert (root / STAMP).stat().st_mtime_ns == before


def test_run_without_a_dataroot_finds_sumo_town_as_av2(home, monkeypatch):
    monkeypatch.setenv("PREDZOO_HOME", str(home))
    stamp = home / "sumo-town-tiny-seed0-av2" / STAMP
    before = stamp.stat().st_mtime_ns
    source = pipeline.sumo_town("tiny", 0, dataset="av2")
    assert source.dataset == "av2" and source.dataroot == home / "sumo-town-tiny-seed0-av2"
    assert stamp.stat().st_mtime_ns == before  # reused, not simulated again


def test_crop_keeps_lanes_near_the_centre_and_their_outside_successors():
    east = LaneRecord("east", np.array([[0.0, 0.0], [100.0, 0.0]]), outgoing=["far"])
    far = LaneRecord("far", np.array([[400.0, 0.0], [500.0, 0.0]]), incoming=["east"])
    crossing = np.array([[40.0, -5.0], [44.0, -5.0], [44.0, 5.0], [40.0, 5.0]])
    area = np.array([[-10.0, -10.0], [600.0, -10.0], [600.0, 10.0], [-10.0, 10.0]])
    layers = MapLayers("boston-seaport", [east, far], drivable_areas=[area], ped_crossings=[crossing])
    town = TownMapJson.from_layers(layers)
    cropped = town.crop(np.array([50.0, 0.0]), radius=100.0)
    lanes = cropped["lane_segments"]
    assert list(lanes) == ["1"]  # "east" (sorted keys: east = 1, far = 2); "far" lies outside
    assert lanes["1"]["successors"] == [2]
    (area_rec,) = cropped["drivable_areas"].values()
    xs = [p["x"] for p in area_rec["area_boundary"]]
    assert min(xs) == -10.0 and max(xs) == 150.0  # clipped to the square
    (cross,) = cropped["pedestrian_crossings"].values()
    assert len({cross["id"], area_rec["id"], 1, 2}) == 4  # ids unique within the map


def test_crossing_edges_are_the_long_sides_in_one_direction():
    e1, e2 = _crossing_edges(np.array([[0.0, 0.0], [3.0, 0.0], [3.0, 10.0], [0.0, 10.0]]))
    assert np.isclose(np.linalg.norm(e1[1] - e1[0]), 10.0) and np.isclose(np.linalg.norm(e2[1] - e2[0]), 10.0)
    assert np.dot(e1[1] - e1[0], e2[1] - e2[0]) > 0


def test_synth_names_an_unknown_format_in_one_line(tmp_path, capsys):
    assert main(["data", "synth", "--format", "av3", "--out", str(tmp_path / "x"), "--preset", "tiny"]) == 1
    err = capsys.readouterr().err
    assert "av3" in err and "av2" in err and len(err.strip().splitlines()) == 1
    assert not (tmp_path / "x").exists()


def test_only_lanes_near_the_target_become_nodes_and_the_sample_is_the_same(root, monkeypatch):
    import dataclasses

    import predzoo_plugins.datasets.av2.adapter as av2_adapter

    adapter = AV2Adapter(root)
    tokens = adapter.split_tokens("val")[:6]
    near = [adapter.build(t)[0] for t in tokens]
    real = av2_adapter.lane_graph_of
    monkeypatch.setattr(av2_adapter, "lane_graph_of", lambda m, n, c, centre=None: real(m, n, c, None))
    everything = [adapter.build(t)[0] for t in tokens]
    for a, b in zip(near, everything, strict=True):
        for f in dataclasses.fields(a):
            x, y = getattr(a, f.name), getattr(b, f.name)
            assert np.array_equal(x, y) if isinstance(x, np.ndarray) else x == y, f.name


def test_lanes_near_keeps_a_long_lane_through_the_circle_and_drops_one_beyond():
    from types import SimpleNamespace

    from predzoo_plugins.datasets.av2.adapter import lanes_near

    def lane(x0, x1, y):
        edge = SimpleNamespace(xyz=np.array([[x0, y, 0.0], [x1, y, 0.0]]))
        return SimpleNamespace(left_lane_boundary=edge, right_lane_boundary=edge)

    segments = {1: lane(-500.0, 500.0, 10.0), 2: lane(-500.0, 500.0, 120.0), 3: lane(200.0, 300.0, 0.0)}
    assert lanes_near(segments, np.array([0.0, 0.0]), 100.0) == [1]


def test_build_dataroot_rebuilds_an_incomplete_one_and_never_replaces_another_format(tmp_path):
    from predzoo.synth.sumo_town import build_dataroot

    out = tmp_path / "town"
    out.mkdir()
    (out / STAMP).write_text(json.dumps({"preset": "tiny", "seed": 0, "format": "av2"}))  # no split folders
    calls = []

    def fill(partial):
        calls.append(partial)
        (partial / "val").mkdir()
        return {}

    complete = lambda root: (root / "val").is_dir()  # noqa: E731
    assert build_dataroot(out, {"preset": "tiny", "seed": 0, "format": "av2"}, fill, complete) == out
    assert len(calls) == 1 and (out / "val").is_dir()
    build_dataroot(out, {"preset": "tiny", "seed": 0, "format": "av2"}, fill, complete)
    assert len(calls) == 1  # complete now: reused
    with pytest.raises(FileExistsError, match="in av2 format, not nuscenes"):
        build_dataroot(out, {"preset": "tiny", "seed": 0, "format": "nuscenes"}, fill)
    assert (out / "val").is_dir() and len(calls) == 1
