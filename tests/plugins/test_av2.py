"""The Argoverse 2 dataset plugin on a known-geometry fixture written through ``av2``'s own serializer.

Hand-computed expectations (fixture: plugins/datasets/av2/fixture.py; the focal vehicle at (0, −8) on
lane 1, heading north; the extent [−50, 50] × [−20, 80] m about it keeps global y ≥ −28):

* lane 1 (40 m: 41 poses in 3 nodes of 14, 14, 13) keeps 2, 14, 13 poses; lane 2 (31: 16, 15); the turn
  (its 10-point centerline is 23.5 m: 25 poses, 13 + 12); lane 4 (16, 15); lane 5 like lane 1.
  Nodes: 0–2 lane 1, 3–4 lane 2, 5–6 lane 3, 7–8 lane 4, 9–11 lane 5.
* successors: along each lane, 2 → 3 and 2 → 5 (lane 1 into lanes 2 and 3), 6 → 7 (the turn into lane 4).
* proximal: lane 1 and its left neighbour lane 5, 3.5 m apart, wherever their poses are within 4 m
  (node ranges one pose apart): (0, 9) (0, 10) (1, 9) (1, 10) (1, 11) (2, 10) (2, 11); lane 2's and the
  turn's first poses at the junction (3, 5); lane 5's end beside both (3, 11) (5, 11).
* the crosswalk (17.5 < y < 21.5) covers lane 2's poses at y = 18…21 (poses 47–50); no stop lines.
* the traversal: lane 1's last node, both halves of the turn, lane 4's first node.
"""

from __future__ import annotations

import json
import math

import numpy as np
import pytest
import torch

pytest.importorskip("av2")

from predzoo_plugins.datasets.av2 import AV2Adapter
from predzoo_plugins.datasets.av2.evaluation import AV2Metrics, av2_scores
from predzoo_plugins.datasets.av2.fixture import write_av2_fixture, write_scenario

from predzoo.data.adapter import DEFAULT_DATASET
from predzoo.data.scene import SkipSample
from predzoo.errors import DatarootError, PredzooError
from predzoo.model.types import Prediction
from predzoo.registry import open_dataset

BAD = {
    "bad-nomap": ("no_map", "holds no log_map_archive_*.json"),
    "bad-nofocal": ("no_focal_track", "focal track 'absent' is not among its 5 tracks"),
    "bad-short": ("short_focal_track", "has 80 of 110 steps (8.0 s of 11 s)"),
    "bad-type": ("unknown_object_type", "'hovercraft' is not a valid ObjectType"),
}


@pytest.fixture(scope="module")
def root(tmp_path_factory):
    variants = {
        "bad-nomap": "no_map",
        "bad-nofocal": "no_focal",
        "bad-short": "short_focal",
        "bad-type": "unknown_type",
        "bad-succ": "missing_successor",
    }
    return write_av2_fixture(tmp_path_factory.mktemp("av2"), variants)


@pytest.fixture(scope="module")
def adapter(root):
    return AV2Adapter(root)


@pytest.fixture(scope="module")
def sample(adapter):
    s, notes = adapter.build("val/fixture-val-0")
    s.validate()
    return s, notes


@pytest.fixture(scope="module")
def pose_rules_sample(root):
    """The sample under the crop and proximal rules of the caches before schema 3 (poses cut at the extent, proximal
    edges by pose pairs), which the hand-computed graph below was worked out for."""
    import dataclasses

    scene = dataclasses.replace(AV2Adapter.default_scene(), crop="pose", proximal_yaw_of="pose")
    s, notes = AV2Adapter(root, scene=scene).build("val/fixture-val-0")
    s.validate()
    return s, notes


def test_registered_with_its_own_time_base():
    from predzoo.registry import get_dataset_cls, list_datasets

    assert "av2" in list_datasets()
    scene = get_dataset_cls("av2").default_scene()
    assert (scene.frequency_hz, scene.past_steps, scene.future_steps) == (10.0, 50, 60)


def test_splits_hold_out_train_val_from_train(adapter, root):
    assert AV2Adapter.recognizes(root)
    assert adapter.split_tokens("train_val") == ["train/fixture-train-0"]
    assert adapter.split_tokens("train") == ["train/fixture-train-1", "train/fixture-train-2"]
    assert "val/fixture-val-1" in adapter.split_tokens("val")


def test_lane_nodes_edges_and_flags_match_the_hand_computed_graph(pose_rules_sample):
    s, _ = pose_rules_sample
    assert s.node_lengths.tolist() == [2, 14, 13, 16, 15, 13, 12, 16, 15, 2, 14, 13]
    assert s.succ_edges.tolist() == [
        [0, 1],
        [1, 2],
        [2, 3],
        [2, 5],
        [3, 4],
        [5, 6],
        [6, 7],
        [7, 8],
        [9, 10],
        [10, 11],
    ]
    prox = {tuple(e) for e in s.prox_edges.tolist()}
    half = {(0, 9), (0, 10), (1, 9), (1, 10), (1, 11), (2, 10), (2, 11), (3, 5), (3, 11), (5, 11)}
    assert prox == half | {(v, u) for u, v in half}
    assert np.flatnonzero(s.node_poses[:, 4]).tolist() == [47, 48, 49, 50]
    assert not s.node_poses[:, 3].any()  # AV2 maps have no stop lines
    # lane 1's poses run north along x = 0 from the target (at the origin) back to y = −20
    lane1 = s.node_poses[: 2 + 14 + 13]
    np.testing.assert_allclose(lane1[:, 0], 0.0, atol=1e-4)
    np.testing.assert_allclose(lane1[:, 1], np.arange(-20, 9), atol=1e-4)
    np.testing.assert_allclose(lane1[:, 2], math.pi / 2, atol=1e-5)


def test_default_rules_keep_edge_nodes_whole_and_proximal_edges_within_the_pose_rules(
    sample, pose_rules_sample
):
    s, old = sample[0], pose_rules_sample[0]
    # the same nodes and successors; the two nodes the extent cut (2 poses each) are whole again
    assert s.succ_edges.tolist() == old.succ_edges.tolist()
    assert s.node_lengths.tolist() == [14, 14, 13, 16, 15, 13, 12, 16, 15, 14, 14, 13]
    kept = s.node_lengths == old.node_lengths
    assert kept.sum() == 10
    # node-direction proximal edges are a subset of the pose-pair ones (equal on this fixture), symmetric
    prox, old_prox = ({tuple(e) for e in x.prox_edges.tolist()} for x in (s, old))
    assert prox <= old_prox and all((v, u) in prox for u, v in prox)


def test_traversal_takes_the_turn(sample):
    s, _ = sample
    assert s.start_nodes.tolist() == [2]
    assert s.gt_node_seq.tolist() == [2, 5, 6, 7]
    assert s.gt_edges.tolist() == [[2, 5], [5, 6], [6, 7], [7, -1]]


def test_agents_and_motion_states(sample):
    s, notes = sample
    assert s.target_hist.shape == (50, 5) and s.target_future.shape == (60, 2)
    # by track id (av2's loader groups by it): the cyclist fragment, the pedestrian, the scored vehicle;
    # the static cone is left out
    assert s.agent_hist.shape == (3, 50, 6)
    assert s.agent_hist[:, -1, 5].tolist() == [0.0, 1.0, 0.0]
    assert s.agent_hist_mask.sum(axis=1).tolist() == [10, 50, 50]
    np.testing.assert_allclose(s.target_hist[-1], [0, 0, 6.0, 0, 0], atol=1e-4)  # 6 m/s, straight
    np.testing.assert_allclose(s.target_future[-1], [19.4 - 0.0, 23.0], atol=0.1)  # 4.4 m into lane 4
    assert notes["target_motion_filled_track_start"] == 2  # speed at step 0, acceleration at 0 and 1


@pytest.mark.parametrize("name", sorted(BAD))
def test_bad_scenarios_are_skipped_with_one_line(adapter, name):
    reason, text = BAD[name]
    with pytest.raises(SkipSample) as info:
        adapter.build(f"val/{name}")
    assert info.value.reason == reason
    assert text in str(info.value) and "\n" not in str(info.value)


def test_a_missing_successor_drops_the_edge_and_is_noted(adapter):
    s, notes = adapter.build("val/bad-succ")
    assert notes["missing_successor"] == 1
    assert s.gt_node_seq.tolist() == [2, 5, 6, 7]


def test_empty_and_unknown_splits_are_one_line(tmp_path):
    (tmp_path / "val").mkdir()
    with pytest.raises(DatarootError, match="AV2 split 'val' is empty"):
        AV2Adapter(tmp_path).split_tokens("val")
    with pytest.raises(DatarootError, match="unknown AV2 split 'test'"):
        AV2Adapter(tmp_path).split_tokens("test")


def test_prepare_keeps_the_good_scenarios_and_names_the_bad(root, tmp_path):
    from predzoo.data.cache import prepare
    from predzoo.data.dataset import CacheDataset

    summary = prepare(open_dataset("av2", root, version=""), "val", tmp_path / "c")
    assert summary.written == 3  # two fixture scenarios and the one with a missing successor
    assert dict(summary.skipped) == {r: 1 for r, _ in BAD.values()}
    assert "hovercraft" in summary.skip_examples["unknown_object_type"]
    ds = CacheDataset(tmp_path / "c")
    assert ds.config.future_steps == 60 and len(ds) == 3


def test_metrics_equal_av2s_own_functions():
    from av2.datasets.motion_forecasting.eval import metrics as m

    rng = np.random.default_rng(0)
    future = np.cumsum(rng.normal(size=(60, 2)), axis=0)
    traj = future[None] + rng.normal(scale=[[[3.0]]] * np.arange(1, 11)[:, None, None], size=(10, 60, 2))
    probs = np.sort(rng.dirichlet(np.ones(10)))[::-1].copy()
    got = av2_scores(traj, probs, future)
    top, p = traj[:6], probs[:6] / probs[:6].sum()
    fde = np.linalg.norm(top[:, -1] - future[-1], axis=-1)
    assert got["minFDE_6"] == pytest.approx(fde.min())
    assert got["minADE_6"] == pytest.approx(np.linalg.norm(top - future, axis=-1).mean(-1).min())
    assert got["MissRate_2_6"] == float((fde > 2.0).all())
    assert got["brier-minFDE_6"] == pytest.approx(fde.min() + (1 - p[fde.argmin()]) ** 2)
    assert got["brier-minFDE_6"] == pytest.approx(m.compute_brier_fde(top, future, p).min())
    assert got["minFDE_1"] == pytest.approx(fde[0]) and got["brier-minFDE_1"] == pytest.approx(fde[0])
    acc = AV2Metrics()
    batch = type("B", (), {"target_future": torch.tensor(future)[None]})()
    acc.update(Prediction(traj=torch.tensor(traj)[None], probs=torch.tensor(probs)[None]), batch)
    assert acc.compute() == pytest.approx(got)


def test_dataset_names_are_checked_up_front(tmp_path, capsys):
    from predzoo.cli import main

    assert (
        main(
            [
                "data",
                "prepare",
                "--dataset",
                "av3",
                "--dataroot",
                str(tmp_path),
                "--split",
                "val",
                "--out",
                str(tmp_path / "c"),
            ]
        )
        == 1
    )
    err = capsys.readouterr().err
    assert "unknown dataset 'av3' (known: av2, nuscenes); did you mean 'av2'?" in err
    assert not (tmp_path / "c").exists()
    with pytest.raises(PredzooError, match="unknown av2 split 'tset'"):
        from predzoo.commands.checks import check_split

        check_split("av2", "tset")


@pytest.mark.slow
def test_run_on_the_fixture_end_to_end(root, tmp_path, monkeypatch):
    from predzoo.cli import main

    monkeypatch.setenv("PREDZOO_HOME", str(tmp_path / "home"))
    out = tmp_path / "runs"
    args = [
        "run",
        "--dataset",
        "av2",
        "--dataroot",
        str(root),
        "--budget",
        "tiny",
        "--out",
        str(out),
        "--workers",
        "1",
    ]
    assert main(args) == 0
    metrics = json.loads((out / "gat2-pgp-seed0" / "metrics.json").read_text())
    for name in ("minADE_6", "minFDE_6", "MissRate_2_6", "brier-minFDE_6", "OffRoadRate"):
        assert name in metrics["metrics"] and name in metrics["constant_velocity"]
    assert metrics["run"]["future_steps"] == 60
    assert metrics["samples"] == 3


def test_scenario_writer_round_trips_through_av2(tmp_path):
    from av2.datasets.motion_forecasting.scenario_serialization import load_argoverse_scenario_parquet
    from av2.map.map_api import ArgoverseStaticMap

    folder = write_scenario(tmp_path, "val", "one")
    scenario = load_argoverse_scenario_parquet(folder / "scenario_one.parquet")
    assert scenario.focal_track_id == "focal" and len(scenario.tracks) == 5
    static_map = ArgoverseStaticMap.from_json(folder / "log_map_archive_one.json")
    assert sorted(static_map.vector_lane_segments) == [1, 2, 3, 4, 5]
    assert static_map.vector_lane_segments[1].successors == [2, 3]


# -- submit, evaluate and leaderboard on AV2 ------------------------------------------------------------


@pytest.fixture(scope="module")
def caches(root, tmp_path_factory):
    """AV2 caches of the fixture: ``train`` (2 scenarios) and ``val`` (3: two plus the missing successor)."""
    from predzoo.data.cache import prepare

    out = tmp_path_factory.mktemp("av2-caches")
    for split in ("train", "val"):
        prepare(open_dataset("av2", root, version=""), split, out / split)
    return out


@pytest.fixture(scope="module")
def trained(caches, tmp_path_factory):
    """A run trained on the AV2 fixture for one tiny epoch (20 trajectory samples: probabilities tie)."""
    from predzoo.cli import main

    run = tmp_path_factory.mktemp("av2-run") / "run"
    args = ["train", "--train-cache", str(caches / "train"), "--val-cache", str(caches / "val")]
    args += ["--out", str(run), "--budget", "tiny", "--num-samples", "20", "--finetune-epochs", "0"]
    assert main(args) == 0
    return run


def val_batch(caches):
    from predzoo.data.batch import collate
    from predzoo.data.dataset import CacheDataset

    ds = CacheDataset(caches / "val")
    return collate([ds[i] for i in range(len(ds))])


def observed_pose(root, scenario_id: str) -> tuple[np.ndarray, float]:
    """The focal track's city position and heading at the last observed step, read by av2 (not the cache)."""
    from av2.datasets.motion_forecasting.scenario_serialization import load_argoverse_scenario_parquet

    scenario = load_argoverse_scenario_parquet(root / "val" / scenario_id / f"scenario_{scenario_id}.parquet")
    focal = next(t for t in scenario.tracks if t.track_id == scenario.focal_track_id)
    state = next(s for s in focal.object_states if s.timestep == 49)
    return np.array(state.position, np.float64), float(state.heading)


def to_city(local: np.ndarray, xy: np.ndarray, heading: float) -> np.ndarray:
    """Agent frame (heading along +y, left along −x) to the city frame: turn by heading − π/2, then shift."""
    a = heading - math.pi / 2
    rot = np.array([[math.cos(a), -math.sin(a)], [math.sin(a), math.cos(a)]])
    return np.asarray(local, np.float64) @ rot.T + xy


def read_back(path):
    from av2.datasets.motion_forecasting.eval.submission import ChallengeSubmission

    return ChallengeSubmission.from_parquet(path).predictions


def test_submission_parquet_reads_back_in_the_city_frame_top6_renormalised(caches, tmp_path):
    from predzoo_plugins.datasets.av2.submission import write_av2_submission

    from predzoo.data.dataset import CacheDataset
    from predzoo.data.scene import AgentFrame

    batch = val_batch(caches)
    b = batch.size
    assert b == 3
    # poses of any heading (the fixture's focal track heads north, where a wrong turn would not show)
    batch.origin = torch.tensor([[1000.0, 2000.0, 0.3], [-512.25, 77.5, -2.4], [3.0, -4.0, math.pi]])
    g = torch.Generator().manual_seed(0)
    traj = torch.randn(b, 10, 60, 2, generator=g).cumsum(2)
    probs = torch.tensor(
        [
            [0.05, 0.3, 0.1, 0.2, 0.1, 0.05, 0.05, 0.05, 0.05, 0.05],  # ties, also at the 6/7 cut
            [0.01, 0.02, 0.03, 0.04, 0.05, 0.06, 0.07, 0.08, 0.09, 0.55],  # least likely first
            [0.0] * 10,  # no mass: uniform over the 6
        ]
    )
    pred = Prediction(traj=traj, probs=probs)
    n = write_av2_submission(tmp_path / "sub.parquet", [(batch, pred)], CacheDataset(caches / "val").config)
    assert n == 3 and not list(tmp_path.glob(".*tmp"))
    got = read_back(tmp_path / "sub.parquet")
    assert sorted(got) == ["bad-succ", "fixture-val-0", "fixture-val-1"]
    for i, token in enumerate(batch.tokens):
        sid = batch.map_names[i]
        p, tracks = got[sid]
        assert token == f"focal_{sid}" and list(tracks) == ["focal"]
        order = np.argsort(-probs[i].numpy(), kind="stable")[:6]  # predzoo's ranking: ties in decoder order
        top = probs[i].numpy()[order].astype(np.float64)
        want_p = top / top.sum() if top.sum() > 0 else np.full(6, 1 / 6)
        np.testing.assert_allclose(p, want_p, rtol=0, atol=1e-12)
        assert np.all(np.diff(p) < 0)
        x, y, yaw = batch.origin[i].tolist()
        want = to_city(traj[i, order].numpy(), np.array([x, y]), yaw)
        assert tracks["focal"].shape == (6, 60, 2)
        np.testing.assert_allclose(tracks["focal"], want, rtol=0, atol=1e-6)
        # and the adapter's own frame maps them back onto the predictions
        local = AgentFrame(np.array([x, y]), yaw).to_local(tracks["focal"])
        np.testing.assert_allclose(local, traj[i, order].numpy(), rtol=0, atol=1e-6)


def test_submitted_ground_truth_is_the_scenarios_own_future(caches, root, tmp_path):
    from av2.datasets.motion_forecasting.scenario_serialization import load_argoverse_scenario_parquet
    from predzoo_plugins.datasets.av2.submission import write_av2_submission

    from predzoo.data.dataset import CacheDataset

    batch = val_batch(caches)
    pred = Prediction(traj=batch.target_future[:, None], probs=torch.ones(batch.size, 1))
    write_av2_submission(tmp_path / "gt.parquet", [(batch, pred)], CacheDataset(caches / "val").config)
    got = read_back(tmp_path / "gt.parquet")
    for sid in ("fixture-val-0", "bad-succ"):
        scenario = load_argoverse_scenario_parquet(root / "val" / sid / f"scenario_{sid}.parquet")
        focal = next(t for t in scenario.tracks if t.track_id == "focal")
        future = np.array([s.position for s in focal.object_states if s.timestep >= 50])
        probs, tracks = got[sid]
        assert probs.tolist() == [1.0]
        np.testing.assert_allclose(tracks["focal"][0], future, rtol=0, atol=1e-4)  # float32 cache


def test_a_cache_of_another_horizon_is_refused_before_any_prediction(tmp_path):
    from predzoo_plugins.datasets.av2.submission import write_av2_submission

    from predzoo.errors import SubmissionError
    from predzoo.scene_config import SceneConfig

    def never():
        raise AssertionError("predicted before the scene was checked")
        yield

    with pytest.raises(SubmissionError, match="takes 60 future points at 10 Hz; this cache has 12 at 2 Hz"):
        write_av2_submission(tmp_path / "sub.parquet", never(), SceneConfig())
    assert not list(tmp_path.iterdir())


def test_submit_and_evaluate_a_trained_run_on_av2(trained, caches, root, tmp_path, capsys):
    from predzoo_plugins.datasets.av2.evaluation import AV2Metrics

    from predzoo.checkpoints import load_model
    from predzoo.cli import main
    from predzoo.data.dataset import CacheDataset, make_loader
    from predzoo.evaluation.evaluate import predictions
    from predzoo.evaluation.metrics import top_modes

    val = caches / "val"
    # the dataset comes from the cache's manifest; --dataset av2 only agrees with it
    assert (
        main(["submit", "--run", str(trained), "--cache", str(val), "--out", str(tmp_path / "a.parquet")])
        == 0
    )
    args = ["submit", "--dataset", "av2", "--run", str(trained), "--cache", str(val)]
    assert main([*args, "--out", str(tmp_path / "b.parquet")]) == 0
    assert "3 predictions written" in capsys.readouterr().out

    model, ckpt = load_model(trained)
    ((batch, pred),) = list(predictions(model, make_loader(CacheDataset(val), 32), seed=ckpt["run"]["seed"]))
    traj, _ = top_modes(pred.traj, pred.probs, 6)
    got = read_back(tmp_path / "a.parquet")
    assert got.keys() == read_back(tmp_path / "b.parquet").keys() == set(batch.map_names)
    for i, sid in enumerate(batch.map_names):
        probs, tracks = got[sid]
        assert list(tracks) == ["focal"] and len(probs) == 6 and probs.sum() == pytest.approx(1.0)
        xy, heading = observed_pose(root, sid)
        np.testing.assert_allclose(tracks["focal"], to_city(traj[i], xy, heading), rtol=0, atol=1e-6)

    ev = ["evaluate", "--dataset", "av2", "--run", str(trained), "--cache", str(val), "--dataroot", str(root)]
    assert main([*ev, "--json"]) == 0
    out = capsys.readouterr().out
    metrics = json.loads(out[out.index("{") : out.rindex("}") + 1])
    bench = AV2Metrics()
    bench.update(pred, batch)
    for name, value in bench.compute().items():
        assert metrics[name] == pytest.approx(value, abs=1e-9), name
    assert "OffRoadRate" in metrics and "minADE_10" in metrics
    assert not (trained / "metrics.json").exists()  # evaluate scores, it does not rewrite the run
    assert main(ev) == 0
    header = next(ln for ln in capsys.readouterr().out.splitlines() if ln.startswith("| Model"))
    assert [c.strip() for c in header.strip("|").split("|")][1:] == list(AV2Adapter.table_metrics)
    # without the dataroot: predzoo's metrics, and one line saying what is missing
    assert main(["evaluate", "--run", str(trained), "--cache", str(val), "--json"]) == 0
    captured = capsys.readouterr()
    assert "brier-minFDE_6" not in captured.out and "minADE_10" in captured.out
    assert "no --dataroot" in captured.err


@pytest.fixture(scope="module")
def nuscenes_cache(fixture_root, tmp_path_factory):
    from predzoo.data.cache import prepare
    from predzoo.synth.fixture import VERSION

    out = tmp_path_factory.mktemp("nus") / "cache"
    prepare(open_dataset(DEFAULT_DATASET, fixture_root, version=VERSION), "mini_val", out, limit=2)
    return out


def one_line_error(capsys) -> str:
    err = capsys.readouterr().err.strip()
    assert err.startswith("error:") and "\n" not in err, err
    return err


@pytest.mark.parametrize(
    ("args", "cache", "out", "message"),
    [
        (
            ["submit", "--dataset", "nuscenes"],
            "nuscenes",
            "sub.parquet",
            "dataset 'nuscenes' submits the nuScenes prediction challenge's submission JSON, a .json file; "
            "got '.parquet'",
        ),
        (["submit"], "av2", "sub.json", "dataset 'av2' submits the AV2 challenge parquet"),
        (["submit"], "av2", "sub", "a .parquet file; got no suffix"),
        (["submit", "--dataset", "av2"], "nuscenes", "sub.parquet", "was prepared from dataset 'nuscenes'"),
        (["evaluate", "--dataset", "nuscenes"], "av2", None, "was prepared from dataset 'av2'"),
        (
            ["submit", "--dataset", "av3"],
            "av2",
            "sub.parquet",
            "unknown dataset 'av3' (known: av2, nuscenes)",
        ),
    ],
)
def test_bad_submit_and_evaluate_input_is_one_line_before_the_model_loads(
    args, cache, out, message, caches, nuscenes_cache, tmp_path, capsys
):
    from predzoo.cli import main

    path = caches / "val" if cache == "av2" else nuscenes_cache
    argv = [*args, "--run", str(tmp_path / "no-such-run"), "--cache", str(path)]
    if out:
        argv += ["--out", str(tmp_path / out)]
    assert main(argv) == 1
    assert message in one_line_error(capsys)
    assert list(tmp_path.iterdir()) == []


@pytest.fixture
def no_submission_dataset():
    """A registered dataset ``nosub``: AV2's scenarios, but no submission format (the default)."""
    from predzoo import hookimpl
    from predzoo.data.adapter import DatasetAdapter
    from predzoo.registry import get_plugin_manager, reset_plugin_manager
    from predzoo.registry.plugin_manager import PluginInfo

    class NoSubmission(AV2Adapter):
        name = "nosub"
        submission_format = DatasetAdapter.__dict__["submission_format"]  # the default, unbound

    class Plugin:
        @hookimpl
        def predzoo_register_datasets(self):
            return [NoSubmission]

    reset_plugin_manager()
    get_plugin_manager().add_plugin(Plugin(), PluginInfo("test-nosub", __name__))
    yield
    reset_plugin_manager()


def test_a_dataset_without_a_submission_format_is_one_line(no_submission_dataset, root, tmp_path, capsys):
    from predzoo.cli import main
    from predzoo.data.cache import prepare

    prepare(open_dataset("nosub", root, version=""), "val", tmp_path / "cache", limit=1)
    args = ["submit", "--run", str(tmp_path / "no-such-run"), "--cache", str(tmp_path / "cache")]
    assert main([*args, "--out", str(tmp_path / "sub.parquet")]) == 1
    err = one_line_error(capsys)
    assert "dataset 'nosub' has no challenge submission format" in err
    assert not (tmp_path / "sub.parquet").exists()


LEADERBOARD_REGISTRY = """
[encoder.gat2]
graph_layer = "gat"
num_layers = 2

[decoder.pgp]
train_samples = 20
eval_samples = 20

[leaderboard.av2_fixture]
caption = "PGP on the AV2 fixture"
metrics = ["minADE_5", "minADE_10", "MissRate_2_5", "OffRoadRate"]
rows = [{ encoder = "gat2", decoder = "pgp", label = "PGP" }]
"""


@pytest.fixture
def leaderboard_args(root, tmp_path, monkeypatch):
    monkeypatch.setenv("PREDZOO_HOME", str(tmp_path / "home"))
    registry = tmp_path / "registry.toml"
    registry.write_text(LEADERBOARD_REGISTRY)
    return ["leaderboard", "--registry", str(registry), "--tables", "av2_fixture", "--budget", "tiny"]


def test_leaderboard_dry_run_keys_its_runs_by_dataset_and_checks_names_first(
    leaderboard_args, no_submission_dataset, root, tmp_path, capsys, monkeypatch
):
    from predzoo.cli import main

    out = tmp_path / "lb"
    keys = {}
    for dataset in ("av2", "nosub", "nuscenes"):  # nosub: AV2's scenarios and horizon, another name
        argv = [*leaderboard_args, "--dataset", dataset, "--dataroot", str(root), "--out", str(out)]
        assert main([*argv, "--dry-run"]) == 0
        (line,) = [ln for ln in capsys.readouterr().out.splitlines() if "seed0" in ln]
        name, keys[dataset], state = line.split(maxsplit=2)
        assert name == "gat2-pgp-seed0" and state == "to train"
    assert len(set(keys.values())) == 3  # another dataset is another run folder
    assert main([*leaderboard_args, "--dataset", "av3", "--dataroot", str(root), "--out", str(out)]) == 1
    assert "unknown dataset 'av3' (known: av2, nosub, nuscenes); did you mean 'av2'?" in one_line_error(
        capsys
    )
    # without --dataroot: SUMO-town in the dataset's format (its writer is tested in test_av2_writer.py)
    from predzoo import pipeline

    asked = []

    def sumo_town(preset, seed, progress=None, dataset="nuscenes"):
        asked.append((preset, dataset))
        return pipeline.DataSource(root, "v1.0-trainval", dataset=dataset)

    monkeypatch.setattr(pipeline, "sumo_town", sumo_town)
    argv = [*leaderboard_args, "--dataset", "av2", "--preset", "tiny", "--out", str(out), "--dry-run"]
    assert main(argv) == 0
    assert asked == [("tiny", "av2")] and keys["av2"] in capsys.readouterr().out
    missing = tmp_path / "no-such-root"
    assert main([*leaderboard_args, "--dataset", "av2", "--dataroot", str(missing), "--out", str(out)]) == 1
    assert f"--dataroot {missing} does not exist" in one_line_error(capsys)
    assert not out.exists() and not (tmp_path / "home").exists()


@pytest.mark.slow
def test_tiny_leaderboard_on_the_av2_fixture_scores_by_av2(leaderboard_args, root, tmp_path):
    from predzoo.cli import main

    out = tmp_path / "lb"
    argv = [*leaderboard_args, "--dataset", "av2", "--dataroot", str(root), "--out", str(out)]
    argv += ["--pretrain-epochs", "1", "--finetune-epochs", "0", "--workers", "1"]
    assert main(argv) == 0
    (run_dir,) = (out / "runs").glob("gat2-pgp-seed0-*")
    metrics = json.loads((run_dir / "metrics.json").read_text())
    # the worker scored the AV2 cache with AV2's own metrics: the dataset reached it through the plan
    assert metrics["run"]["future_steps"] == 60 and metrics["samples"] == 3
    for name in ("minFDE_6", "brier-minFDE_6", "MissRate_2_6"):
        assert name in metrics["metrics"]
    assert json.loads((out / "runs.json").read_text())["plan"]["data"]["dataset"] == "av2"
    assert "av2 `" in (out / "leaderboard.md").read_text()


@pytest.mark.parametrize("decoder", ["pgp", "traversal_only", "lv_only", "goals_lv", "mtp"])
@pytest.mark.parametrize("encoder", ["suc_prox_attn", "gcn2", "gat2"])
def test_every_decoder_and_graph_layer_trains_and_predicts_60_points(caches, encoder, decoder):
    """The zoo on AV2 unchanged: each decoder with no, GCN and GAT graph layers takes its output length
    from the cache (60 points at 10 Hz), and its losses are finite in both stages."""
    from predzoo.checkpoints import build_model
    from predzoo.run_config import RunConfig

    batch = val_batch(caches)
    run = RunConfig(encoder=encoder, decoder=decoder, train_samples=12, eval_samples=12, future_steps=60)
    model = build_model(run)
    for stage in ("pretrain", "finetune"):
        model.set_stage(stage).train()
        pred = model(batch, generator=torch.Generator().manual_seed(0))
        losses = model.loss(batch, pred)
        assert torch.isfinite(losses["total"])
        losses["total"].backward()
    out = model.predict(batch, generator=torch.Generator().manual_seed(0))
    assert out.traj.shape[0] == batch.size and out.traj.shape[-2:] == (60, 2)
    assert torch.isfinite(out.traj).all() and torch.allclose(out.probs.sum(-1), torch.ones(batch.size))
