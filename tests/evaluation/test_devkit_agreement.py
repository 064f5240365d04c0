"""predzoo's numbers are the devkit's: ``predzoo evaluate`` against ``compute_metrics`` on ``predzoo submit``'s
JSON (a model whose modes tie), and OffRoadRate against the devkit's own ``OffRoadRate`` class, on the
fixture and on SUMO-town tiny."""

from __future__ import annotations

import contextlib
import json
from pathlib import Path

import numpy as np
import pytest
import torch
from nuscenes import NuScenes
from nuscenes.eval.prediction.compute_metrics import compute_metrics
from nuscenes.eval.prediction.config import PredictionConfig
from nuscenes.eval.prediction.metrics import (
    MinADEK,
    MinFDEK,
    MissRateTopK,
    OffRoadRate,
    RowMean,
    flatten_metrics,
)
from nuscenes.map_expansion.map_api import NuScenesMap
from nuscenes.prediction import PredictHelper
from predzoo_plugins.datasets.nuscenes.adapter import NuScenesAdapter, SkipSample
from predzoo_plugins.datasets.nuscenes.evaluation import NuScenesEvalMaps
from predzoo_plugins.datasets.nuscenes.submission import submission_records

from predzoo.cli import main
from predzoo.data.batch import collate
from predzoo.evaluation.metrics import MetricAccumulator
from predzoo.model.types import Prediction
from predzoo.synth.fixture import VERSION as FIXTURE_VERSION

KS = [1, 5, 10]


@pytest.fixture(scope="module", params=["fixture", "sumo-town-tiny"])
def dataset(request, fixture_root):
    """(dataroot, version, test split, devkit helper)."""
    if request.param == "fixture":
        root, version, split = Path(fixture_root), FIXTURE_VERSION, "mini_val"
    else:
        root, version, split = request.getfixturevalue("sumo_tiny"), "v1.0-trainval", "val"
    helper = PredictHelper(NuScenes(version=version, dataroot=str(root), verbose=False))
    return root, version, split, helper


def devkit_metrics(root: Path, helper: PredictHelper) -> list:
    """The devkit's metrics; its ``OffRoadRate`` with its own masks, built (by its own ``get_map_mask``)
    only for the maps of this dataroot: its ``__init__`` loads all four locations, absent here."""
    offroad = OffRoadRate.__new__(OffRoadRate)
    offroad._aggregators = [RowMean()]
    offroad.helper = helper
    offroad.pixels_per_meter, offroad.number_of_points = 10, 200
    names = sorted({log["location"] for log in helper.data.log})
    offroad.drivable_area_polygons = {
        name: NuScenesMap(str(root), name).get_map_mask(None, 0, ["drivable_area"], None)[0] for name in names
    }
    return [
        MinADEK(KS, [RowMean()]),
        MinFDEK(KS, [RowMean()]),
        MissRateTopK(KS, [RowMean()], tolerance=2.0),
        offroad,
    ]


def assert_agree(ours: dict[str, float], official: dict[str, float]) -> None:
    for k in KS:
        assert ours[f"minADE_{k}"] == pytest.approx(official[f"MinADEK_{k}"], abs=1e-6)
        assert ours[f"minFDE_{k}"] == pytest.approx(official[f"MinFDEK_{k}"], abs=1e-6)
        assert ours[f"MissRate_2_{k}"] == pytest.approx(official[f"MissRateTopK_2.0_{k}"], abs=1e-6)
    offroad = float(np.ravel(official["OffRoadRate"])[0])
    assert ours["OffRoadRate"] == pytest.approx(offroad, abs=1e-6)


@pytest.mark.slow
def test_evaluate_equals_compute_metrics_on_the_submission(dataset, tmp_path, capsys):
    root, version, split, helper = dataset
    cache, run, sub = tmp_path / "cache", tmp_path / "run", tmp_path / "sub.json"
    prep = ["data", "prepare", "--dataroot", str(root), "--version", version, "--split", split]
    assert main([*prep, "--out", str(cache), "--workers", "1", "--limit", "150"]) == 0
    # 20 samples into 10 clusters: cluster sizes (the probabilities) tie in almost every sample
    train = ["train", "--train-cache", str(cache), "--val-cache", str(cache), "--out", str(run)]
    train += ["--budget", "tiny", "--num-samples", "20", "--pretrain-epochs", "0", "--finetune-epochs", "1"]
    assert main(train) == 0
    capsys.readouterr()
    ev = ["evaluate", "--run", str(run), "--cache", str(cache), "--dataroot", str(root), "--json"]
    assert main(ev) == 0
    ours = json.loads(capsys.readouterr().out)  # stdout is the JSON alone: progress goes to stderr
    assert main(["submit", "--run", str(run), "--cache", str(cache), "--out", str(sub)]) == 0
    raw = json.loads(sub.read_text())

    probs = np.array([r["probabilities"] for r in raw])
    assert np.all(np.diff(probs, axis=1) < 0)  # strictly decreasing as written
    tied = np.isclose(probs[:, 1:], probs[:, :-1], rtol=0, atol=1e-12)
    assert tied.any(axis=1).mean() > 0.5, "the case must have ties"

    metrics = devkit_metrics(root, helper)
    official = flatten_metrics(compute_metrics(raw, helper, PredictionConfig(metrics)), metrics)
    assert_agree(ours, official)

    # what the devkit makes of the same file with the ties left in: another top mode
    for r in raw:
        r["probabilities"] = list(np.round(r["probabilities"], 12))
    flipped = flatten_metrics(compute_metrics(raw, helper, PredictionConfig(metrics[:1])), metrics[:1])
    assert flipped["MinADEK_1"] != pytest.approx(ours["minADE_1"], abs=1e-9)


def scattered(batch, k: int = 10, seed: int = 0) -> Prediction:
    """Modes around the ground truth at scales from 0.3 to 10 m: on and off the road, with turns."""
    g = torch.Generator().manual_seed(seed)
    b = batch.size
    scale = torch.tensor([0.3, 1.0, 3.0, 10.0])[torch.randint(0, 4, (b, k, 1, 1), generator=g)]
    traj = batch.target_future[:, None] + scale * torch.randn(b, k, 12, 2, generator=g).cumsum(2) / 3
    traj[:, -1] = 0.0  # a standing mode: one unique point
    traj[:, -2, 6:] = traj[:, -2, 5:6]  # a mode that stops: 6 unique points
    traj[:, -3, 2:] = traj[:, -3, 1:2]  # 2 unique points: tested as points, no spline
    probs = torch.softmax(torch.randn(b, k, generator=g), -1)
    return Prediction(traj=traj, probs=probs)


@pytest.mark.slow
def test_offroad_equals_the_devkit_class(dataset):
    root, version, split, helper = dataset
    adapter = NuScenesAdapter(root, version)
    tokens = adapter.split_tokens(split)[:200]
    samples = []
    for t in tokens:
        with contextlib.suppress(SkipSample):
            samples.append(adapter.build(t)[0])
    batch = collate(samples)
    prediction = scattered(batch)
    acc = MetricAccumulator(maps=NuScenesEvalMaps.from_adapter(adapter), polygon_offroad=True)
    acc.update(prediction, batch)
    ours = acc.compute()
    raw = submission_records(prediction, batch)
    metrics = devkit_metrics(root, helper)
    official = flatten_metrics(compute_metrics(raw, helper, PredictionConfig(metrics)), metrics)
    assert_agree(ours, official)
    per_sample = acc.per_sample()["OffRoadRate"]
    assert 0.05 < ours["OffRoadRate"] < 0.95 and np.unique(per_sample).size > 3  # not degenerate
    assert "OffRoadRatePolygon" in ours
