"""The challenge submission: frames that invert the adapter's exactly, a JSON round trip, and the
devkit's own ``compute_metrics`` on the file giving predzoo's numbers."""

from __future__ import annotations

import json

import numpy as np
import pytest
import torch
from nuscenes.eval.prediction.compute_metrics import compute_metrics
from nuscenes.eval.prediction.config import PredictionConfig
from nuscenes.eval.prediction.metrics import MinADEK, MinFDEK, MissRateTopK, RowMean, flatten_metrics
from nuscenes.prediction.helper import convert_global_coords_to_local, convert_local_coords_to_global
from predzoo_plugins.datasets.nuscenes.submission import (
    read_submission,
    submission_records,
    to_agent_frame,
    to_devkit,
    write_submission,
)

from predzoo.data.batch import collate
from predzoo.evaluation.maps import global_to_local, local_to_global
from predzoo.evaluation.metrics import MetricAccumulator
from predzoo.model.types import Prediction


@pytest.fixture(scope="module")
def val(adapter):
    tokens = adapter.split_tokens("mini_val")
    return tokens, collate([adapter.build(t)[0] for t in tokens])


def test_frames_invert_the_adapter_and_match_the_devkit(adapter, val):
    tokens, batch = val
    assert adapter.helper is not None
    future = batch.target_future.double().numpy()
    origin = batch.origin.numpy()
    glob = local_to_global(future, origin)
    for i in (0, 17, 42, len(tokens) - 1):
        instance, sample = tokens[i].split("_")
        truth = adapter.helper.get_future_for_agent(instance, sample, 6, in_agent_frame=False)
        np.testing.assert_allclose(glob[i], truth, rtol=0, atol=2e-5)  # the cache stores float32
        # the devkit's conversions, given the target's yaw as a quaternion, to rounding
        yaw = origin[i, 2]
        rotation = [np.cos(yaw / 2), 0.0, 0.0, np.sin(yaw / 2)]
        devkit = convert_local_coords_to_global(future[i], origin[i, :2], rotation)
        np.testing.assert_allclose(glob[i], devkit, rtol=0, atol=1e-9)
        back = convert_global_coords_to_local(truth, origin[i, :2], rotation)
        np.testing.assert_allclose(
            global_to_local(truth[None], origin[i : i + 1])[0], back, rtol=0, atol=1e-9
        )
        # with the annotation's own (9-digit, not quite unit) quaternion the yaw differs by ~1e-9 rad
        ann = adapter.helper.get_sample_annotation(instance, sample)
        devkit_ann = convert_local_coords_to_global(future[i], ann["translation"], ann["rotation"])
        np.testing.assert_allclose(glob[i], devkit_ann, rtol=0, atol=1e-6)
    np.testing.assert_allclose(global_to_local(glob, origin), future, rtol=0, atol=1e-9)


def random_prediction(batch, k: int = 10, seed: int = 0) -> Prediction:
    g = torch.Generator().manual_seed(seed)
    b = batch.size
    scale = torch.tensor([0.3, 1.0, 3.0])[torch.randint(0, 3, (b, k, 1, 1), generator=g)]
    traj = batch.target_future[:, None] + scale * torch.randn(b, k, 12, 2, generator=g).cumsum(2) / 3
    return Prediction(traj=traj, probs=torch.softmax(torch.randn(b, k, generator=g), -1))


def test_submission_round_trip_through_the_devkit(adapter, val, tmp_path):
    tokens, batch = val
    prediction = random_prediction(batch)
    records = []
    for lo in range(0, batch.size, 32):  # written batch by batch, as an evaluation loop would
        idx = slice(lo, lo + 32)
        part = collate([adapter.build(t)[0] for t in tokens[idx]])
        records += submission_records(
            Prediction(traj=prediction.traj[idx], probs=prediction.probs[idx]), part
        )
    path = write_submission(tmp_path / "sub" / "predzoo_inference.json", records)
    raw = json.loads(path.read_text())
    assert [f"{r['instance']}_{r['sample']}" for r in raw] == tokens
    assert set(raw[0]) == {"instance", "sample", "prediction", "probabilities"}
    assert np.asarray(raw[0]["prediction"]).shape == (10, 12, 2)

    # the file reads back to exactly the arrays written
    back = read_submission(path)
    expected = to_devkit(prediction, batch)
    for got, want in zip(back, expected, strict=True):
        assert (got.instance, got.sample) == (want.instance, want.sample)
        np.testing.assert_array_equal(got.prediction, want.prediction)
        np.testing.assert_array_equal(got.probabilities, want.probabilities)
        assert np.all(np.diff(got.probabilities) <= 0)  # most likely first
    ranked = prediction.probs.argsort(-1, descending=True)
    local = torch.take_along_dim(prediction.traj, ranked[:, :, None, None], 1).double().numpy()
    np.testing.assert_allclose(to_agent_frame(back, batch.origin.numpy()), local, rtol=0, atol=1e-9)

    # the devkit's compute_metrics on the file gives predzoo's numbers
    ks = [1, 5, 10]
    metrics = [
        MinADEK(ks, [RowMean()]),
        MinFDEK(ks, [RowMean()]),
        MissRateTopK(ks, [RowMean()], tolerance=2.0),
    ]
    official = flatten_metrics(compute_metrics(raw, adapter.helper, PredictionConfig(metrics)), metrics)
    acc = MetricAccumulator()
    acc.update(prediction, batch)
    ours = acc.compute()
    for k in ks:
        # ground truth: the devkit reads float64 global poses, predzoo the float32 agent frame (~1e-7 apart)
        assert ours[f"minADE_{k}"] == pytest.approx(official[f"MinADEK_{k}"], abs=1e-6)
        assert ours[f"minFDE_{k}"] == pytest.approx(official[f"MinFDEK_{k}"], abs=1e-6)
        assert ours[f"MissRate_2_{k}"] == pytest.approx(official[f"MissRateTopK_2.0_{k}"], abs=1e-9)
    assert 0.0 < ours["MissRate_2_1"] < 1.0


def test_a_target_listed_twice_is_refused(val, tmp_path):
    _, batch = val
    records = submission_records(random_prediction(batch, k=3), batch)
    with pytest.raises(ValueError, match="more than once"):
        write_submission(tmp_path / "dup.json", [*records, records[0]])
    assert not (tmp_path / "dup.json").exists()


def test_more_modes_than_the_challenge_accepts_keeps_the_most_likely(val):
    _, batch = val
    prediction = random_prediction(batch, k=30)
    out = to_devkit(prediction, batch)
    assert out[0].prediction.shape == (25, 12, 2)
    kept = np.sort(prediction.probs[0].double().numpy())[::-1][:25]
    np.testing.assert_array_equal(out[0].probabilities, kept)
    with pytest.raises(ValueError, match="at most 25"):
        to_devkit(prediction, batch, max_modes=30)
