"""SUMO-town: the generated dataroot reads through the devkit, is realistic, seeded, cached and atomic."""

from __future__ import annotations

import hashlib
import json
import time
from pathlib import Path

import numpy as np
import pytest

pytest.importorskip("sumolib")
pytest.importorskip("sumo")

from predzoo.synth.nuscenes_format import MAP_SIZES
from predzoo.synth.sumo_town import PRESETS, STAMP, SumoError, main, read_stamp, synthesize
from predzoo.synth.sumo_town.convert import build_scene, to_poses
from predzoo.synth.sumo_town.network import build_network, read_network
from predzoo.synth.sumo_town.simulate import Fcd
from predzoo.synth.sumo_town.tools import SumoTools, default_sumo_home

SPLITS = ("train", "train_val", "val")


def content_hash(root: Path) -> str:
    """sha256 over every file's relative path and bytes."""
    h = hashlib.sha256()
    for path in sorted(p for p in root.rglob("*") if p.is_file()):
        h.update(str(path.relative_to(root)).encode() + b"\0")
        h.update(path.read_bytes())
    return h.hexdigest()


def leftovers(parent: Path) -> list[str]:
    return sorted(p.name for p in parent.iterdir() if ".partial-" in p.name or ".old-" in p.name)


@pytest.fixture(scope="session")
def quick_root(tmp_path_factory: pytest.TempPathFactory) -> Path:
    return synthesize(tmp_path_factory.mktemp("sumo-town") / "quick", "quick", seed=0)


@pytest.fixture(scope="session")
def nusc(quick_root: Path):
    from nuscenes import NuScenes

    return NuScenes(version="v1.0-trainval", dataroot=str(quick_root), verbose=False)


# --------------------------------------------------------------------------------------- the quick output


@pytest.mark.slow
def test_quick_counts(quick_root: Path) -> None:
    from nuscenes.eval.prediction.splits import get_prediction_challenge_split

    counts = {s: len(get_prediction_challenge_split(s, dataroot=str(quick_root))) for s in SPLITS}
    assert counts["train"] >= 2000
    assert counts["val"] >= 500
    assert counts["train_val"] > 0
    stamp = read_stamp(quick_root)
    assert stamp is not None and stamp["preset"] == "quick" and stamp["seed"] == 0
    assert {s: stamp["counts"][s]["samples"] for s in SPLITS} == counts


def test_devkit_reads_it(quick_root: Path, nusc) -> None:
    from nuscenes.eval.prediction.splits import get_prediction_challenge_split
    from nuscenes.map_expansion.map_api import NuScenesMap
    from nuscenes.prediction import PredictHelper

    helper = PredictHelper(nusc)
    scenes_of = {}
    for split in SPLITS:
        tokens = get_prediction_challenge_split(split, dataroot=str(quick_root))
        assert tokens, split
        scenes_of[split] = {helper.data.get("sample", t.split("_")[1])["scene_token"] for t in tokens}
        inst, sample = tokens[len(tokens) // 2].split("_")
        future = helper.get_future_for_agent(inst, sample, 6, in_agent_frame=True)
        past = helper.get_past_for_agent(inst, sample, 2, in_agent_frame=True)
        assert future.shape == (12, 2)
        assert past.shape[0] >= 1
        assert np.isfinite(helper.get_velocity_for_agent(inst, sample))
    assert not scenes_of["train"] & scenes_of["val"]
    assert not scenes_of["train"] & scenes_of["train_val"]
    assert not scenes_of["train_val"] & scenes_of["val"]

    maps = read_stamp(quick_root)["maps"]
    assert {nusc.get("log", s["log_token"])["location"] for s in nusc.scene} == set(maps)
    for name in maps:
        nmap = NuScenesMap(dataroot=str(quick_root), map_name=name)
        assert len(nmap.lane) > 50 and len(nmap.lane_connector) > 50
        assert nmap.ped_crossing and nmap.walkway and nmap.stop_line and nmap.drivable_area
        xy = np.array([[n["x"], n["y"]] for n in nmap.node])
        width, height = MAP_SIZES[name]
        assert (xy > 0).all() and (xy[:, 0] < width).all() and (xy[:, 1] < height).all()
        # a lane's outgoing connector starts where the lane ends
        lane = nmap.lane[0]
        out = nmap.get_outgoing_lane_ids(lane["token"])
        assert out
        end = np.array(nmap.discretize_lanes([lane["token"]], 1.0)[lane["token"]])[-1, :2]
        start = np.array(nmap.discretize_lanes([out[0]], 1.0)[out[0]])[0, :2]
        assert np.linalg.norm(end - start) < 1.0


def test_categories_and_sizes(nusc) -> None:
    cats = {a["category_name"] for a in nusc.sample_annotation}
    assert {"vehicle.car", "human.pedestrian.adult"} <= cats
    assert cats & {"vehicle.truck", "vehicle.bus.rigid", "vehicle.motorcycle"}
    car = next(a for a in nusc.sample_annotation if a["category_name"] == "vehicle.car")
    width, length, _ = car["size"]
    assert 1.5 < width < 2.2 and 4.0 < length < 5.5


@pytest.mark.slow
def test_realism(quick_root: Path, capsys: pytest.CaptureFixture[str]) -> None:
    """Through the command: the figures the docs quote, with margins."""
    assert main(["report", str(quick_root), "--json"]) == 0
    rep = json.loads(capsys.readouterr().out)
    assert rep["vehicles_on_drivable"] >= 0.995
    assert all(rep["checks"].values()), rep["checks"]
    for manoeuvre, share in rep["manoeuvres"].items():
        assert share >= 0.02, (manoeuvre, rep["manoeuvres"])
    assert rep["manoeuvre_counts"]["stopping"] > 0 and rep["manoeuvre_counts"]["starting"] > 0
    assert rep["pedestrian_annotations"] > 1000
    assert rep["samples_with_pedestrians"] > 0.5


def test_cached(quick_root: Path) -> None:
    stamp_mtime = (quick_root / STAMP).stat().st_mtime_ns
    stages: list[str] = []
    t = time.perf_counter()
    again = synthesize(quick_root, "quick", seed=0, progress=lambda stage, f: stages.append(stage))
    assert time.perf_counter() - t < 2.0
    assert again == quick_root and stages == ["cached"]
    assert (quick_root / STAMP).stat().st_mtime_ns == stamp_mtime
    assert main(["synth", "--out", str(quick_root), "--preset", "quick", "--seed", "0"]) == 0


# ------------------------------------------------------------------------------ determinism and replacing


@pytest.mark.slow
def test_seeded_and_replaced(tmp_path: Path) -> None:
    a = synthesize(tmp_path / "a", "tiny", seed=0)
    b = synthesize(tmp_path / "b", "tiny", seed=0)
    assert content_hash(a) == content_hash(b)
    # another seed into an existing dataroot: regenerated in place, and different
    b = synthesize(tmp_path / "b", "tiny", seed=1)
    assert read_stamp(b)["seed"] == 1
    assert content_hash(a) != content_hash(b)
    assert leftovers(tmp_path) == []


# --------------------------------------------------------------------------------------------- failures


def test_unknown_preset(tmp_path: Path) -> None:
    with pytest.raises(ValueError, match=r"known: full, leaderboard, quick, tiny"):
        synthesize(tmp_path / "x", "huge")


def test_missing_binary(tmp_path: Path) -> None:
    empty = tmp_path / "no-sumo"
    empty.mkdir()
    with pytest.raises(SumoError, match="netgenerate"):
        synthesize(tmp_path / "out", "tiny", sumo_home=empty)
    assert not (tmp_path / "out").exists()
    assert leftovers(tmp_path) == []


def test_failed_simulation_leaves_nothing(tmp_path: Path) -> None:
    """A SUMO whose ``sumo`` fails after the network and demand are built: its stderr reaches the error."""
    real = default_sumo_home()
    fake = tmp_path / "fake-sumo"
    (fake / "bin").mkdir(parents=True)
    for name in ("netgenerate", "duarouter"):
        (fake / "bin" / name).symlink_to(real / "bin" / name)
    for name in ("tools", "data"):
        (fake / name).symlink_to(real / name)
    sumo = fake / "bin" / "sumo"
    sumo.write_text("#!/bin/sh\necho 'Error: the simulation broke down (test)' >&2\nexit 1\n")
    sumo.chmod(0o755)
    out = tmp_path / "out"
    with pytest.raises(SumoError, match="simulation broke down"):
        synthesize(out, "tiny", sumo_home=fake)
    assert not out.exists()
    assert leftovers(tmp_path) == []
    assert main(["synth", "--out", str(out), "--preset", "tiny", "--sumo-home", str(fake)]) == 1


def test_refuses_foreign_folder(tmp_path: Path) -> None:
    (tmp_path / "mine.txt").write_text("not a dataroot")
    with pytest.raises(FileExistsError, match=STAMP):
        synthesize(tmp_path, "tiny")


# ------------------------------------------------------------------------------------- networks, geometry


@pytest.mark.parametrize("spec", PRESETS["full"].maps, ids=lambda s: s.map_name)
def test_networks_fit_their_box(spec, tmp_path: Path) -> None:
    net = build_network(SumoTools(), spec, seed=1, workdir=tmp_path)
    sumo_net = read_network(net, spec.map_name, spec.margin)
    layers = sumo_net.layers
    width, height = MAP_SIZES[spec.map_name]
    x0, y0, x1, y1 = sumo_net.bounds
    assert x0 > 0 and y0 > 0 and x1 < width and y1 < height
    kinds = {lane.key: lane.kind for lane in layers.lanes}
    assert sum(k == "lane" for k in kinds.values()) > 50
    assert len(layers.stop_lines) > 20 and len(layers.ped_crossings) > 20 and layers.walkways
    centre = {lane.key: lane.centerline for lane in layers.lanes}
    assert len(kinds) == len(layers.lanes)  # keys are unique
    for lane in layers.lanes:
        if lane.kind == "lane_connector":
            # one connector per connection, two-piece internal lanes merged: lane -> connector -> lane
            assert len(lane.incoming) == 1 and len(lane.outgoing) == 1
            src, dst = lane.incoming[0], lane.outgoing[0]
            assert kinds[src] == "lane" and kinds[dst] == "lane"
            assert np.linalg.norm(centre[src][-1] - lane.centerline[0]) < 0.5
            assert np.linalg.norm(lane.centerline[-1] - centre[dst][0]) < 0.5
    # only the entry and exit stubs at the border are dead ends
    plain = [lane for lane in layers.lanes if lane.kind == "lane"]
    assert sum(bool(lane.outgoing) for lane in plain) >= 0.8 * len(plain)
    assert sum(bool(lane.incoming) for lane in plain) >= 0.8 * len(plain)


def test_centres_and_tracks() -> None:
    """Front bumper to box centre; an agent that leaves the radius and comes back is a new track."""
    frames = np.arange(41)
    # ego e drives along +x at 10 m/s; car c (5 m long) drives along +y through the scene and back out
    ego_x = 100.0 + 5.0 * frames
    far = (frames >= 10) & (frames < 20)
    c_y = np.where(far, 1000.0, 100.0)
    fcd = Fcd(
        frame=np.r_[frames, frames] + 400,
        agent=np.r_[np.zeros(41, int), np.ones(41, int)],
        x=np.r_[ego_x, np.full(41, 150.0)],
        y=np.r_[np.full(41, 100.0), c_y],
        angle=np.r_[np.full(41, 90.0), np.zeros(41)],
        speed=np.r_[np.full(41, 10.0), np.zeros(41)],
        ids=np.array(["e", "c"]),
        types=np.array(["car_normal", "car_normal"]),
    )
    poses = to_poses(fcd, offset=np.array([10.0, 20.0]))
    half = 4.7 / 2
    ego = np.flatnonzero(poses.agent == 0)
    assert np.allclose(poses.xy[ego[0]], [100.0 - half + 10.0, 120.0])
    assert np.allclose(poses.yaw[ego], 0.0)
    c = np.flatnonzero(poses.agent == 1)
    assert np.allclose(poses.yaw[c], np.pi / 2) and np.allclose(poses.xy[c[0]], [160.0, 100.0 - half + 20.0])
    ego_track = (0, poses.xy[ego], poses.yaw[ego])
    scene = build_scene(poses, 400, ego_track, 200.0, "boston-seaport", 0, "")
    tracks = {t.key: t for t in scene.agents}
    assert sorted(tracks) == ["c-0", "c-1", "e-0"]
    assert (tracks["c-0"].first_frame, len(tracks["c-0"].poses)) == (0, 10)
    assert (tracks["c-1"].first_frame, len(tracks["c-1"].poses)) == (20, 21)
    assert tracks["e-0"].size == (1.85, 4.7, 1.55)
    assert np.diff(scene.timestamps_us).tolist() == [500_000] * 40


def test_presets_fit_the_splits() -> None:
    from predzoo.synth.sumo_town.presets import SPLIT_CAPACITY

    for preset in PRESETS.values():
        for split in SPLITS:
            assert preset.slots[split] * preset.egos_per_slot * len(preset.maps) > 0
        assert preset.end_s() > preset.warmup_s
    assert {m.map_name for m in PRESETS["full"].maps} == set(MAP_SIZES)
    assert SPLIT_CAPACITY == {"train": 500, "train_val": 200, "val": 150}


def test_the_leaderboard_preset_has_the_scenes_a_reviewer_asks_for() -> None:
    lb = PRESETS["leaderboard"]
    scenes = {s: lb.slots[s] * lb.egos_per_slot * len(lb.maps) for s in SPLITS}
    assert scenes["train"] >= 200 and scenes["train_val"] >= 40 and scenes["val"] >= 120
    assert lb.target_every_s is not None and lb.target_every_s >= 20.0  # one target per agent and scene


def test_thinning_keeps_one_target_per_agent_and_window_reproducibly() -> None:
    from predzoo.synth.nuscenes_format import SceneRecord
    from predzoo.synth.sumo_town.targets import thin_targets

    stamps = (np.arange(41) * 500_000).astype(np.int64)  # 20 s at 2 Hz
    scene = SceneRecord("scene-0001", "boston-seaport", stamps, np.zeros((41, 3)), [])
    targets = [(key, f) for f in range(1, 29) for key in ("a", "b")] + [("c", 30)]  # by frame, then agent
    once = thin_targets(scene, targets, 20.0, seed=0)
    assert sorted(k for k, _ in once) == ["a", "b", "c"] and ("c", 30) in once  # one each, any frame
    assert once == [t for t in targets if t in once]  # the original order
    assert once == thin_targets(scene, targets, 20.0, seed=0)
    draws = {tuple(thin_targets(scene, targets, 20.0, seed=s)) for s in range(20)}
    assert len(draws) > 5  # the frame is drawn, not always the first
    every2 = thin_targets(scene, targets, 2.0, seed=0)  # 2 s windows: frames 1-4, 5-8, ... of 28 frames
    assert sum(k == "a" for k, _ in every2) == 7
    frames = sorted(f for k, f in every2 if k == "a")
    assert [(f - 1) // 4 for f in frames] == list(range(7))  # one in each window
    with pytest.raises(ValueError, match="positive"):
        thin_targets(scene, targets, 0.0, seed=0)
