"""The inference-time lane filter of the sampling decoders (``SamplingConfig.lane_filter_dist``):
weighted K-means, the sample-to-lane distance, what the modes become, and the evaluation-time override."""

from __future__ import annotations

import pytest
import torch

from predzoo.checkpoints import build_model, load_model
from predzoo.commands.evaluate import decoder_options
from predzoo.errors import PluginError, PredzooError
from predzoo.model.kmeans import batched_kmeans
from predzoo.model.sampling_decoder import SamplingConfig, SamplingDecoder, lane_distance
from predzoo.model.types import EncoderOutput
from predzoo.run_config import RunConfig


class Clusterer(SamplingDecoder):
    """Only ``summarise``: the part of a sampling decoder under test."""

    name = "clusterer"
    Config = SamplingConfig


def lanes(xs: list[float], length: int = 60) -> EncoderOutput:
    """One target whose lane graph is straight lanes along +y at the given x, poses 1 m apart, with a
    padded pose slot (mask False) at x = 10 that must never count."""
    n = len(xs) + 1
    poses = torch.zeros(1, n, length, 2)
    mask = torch.zeros(1, n, length, dtype=torch.bool)
    for i, x in enumerate(xs):
        poses[0, i, :, 0] = x
        poses[0, i, :, 1] = torch.arange(length, dtype=torch.float32)
        mask[0, i] = True
    poses[0, -1, :, 0] = 10.0  # padding
    poses[0, -1, :, 1] = torch.arange(length, dtype=torch.float32)
    z = torch.zeros(1, n, 4)
    return EncoderOutput(
        motion=torch.zeros(1, 4),
        nodes=z,
        node_mask=mask.any(-1),
        edge_index=torch.zeros(2, 0, dtype=torch.long),
        edge_type=torch.zeros(0, dtype=torch.long),
        start_node_mask=mask.any(-1),
        node_poses=poses,
        node_pose_mask=mask,
    )


def straight(x: float, n: int, seed: int, jitter: float = 0.1) -> torch.Tensor:
    """(n, 12, 2) trajectories along +y at lateral offset ``x``, speeds 2–6 m/s, ``jitter`` m of noise."""
    g = torch.Generator().manual_seed(seed)
    t = torch.arange(1, 13, dtype=torch.float32) * 0.5
    speed = 2.0 + 4.0 * torch.rand(n, 1, generator=g)
    traj = torch.stack([torch.full((n, 12), x), speed * t], -1)
    return traj + jitter * torch.randn(n, 12, 2, generator=g)


def test_unit_weights_change_nothing_and_zero_weights_are_ignored():
    x = torch.randn(2, 300, 6, generator=torch.Generator().manual_seed(0))
    plain = batched_kmeans(x, 5, 20, torch.Generator().manual_seed(3))
    ones = batched_kmeans(x, 5, 20, torch.Generator().manual_seed(3), torch.ones(2, 300))
    assert torch.equal(plain.labels, ones.labels) and torch.equal(plain.centres, ones.centres)
    assert torch.equal(plain.counts.double(), ones.counts.double())

    far = x.clone()
    far[:, 200:] += 1000.0  # a third of the points far away, all of weight 0
    w = torch.ones(2, 300)
    w[:, 200:] = 0.0
    r = batched_kmeans(far, 5, 50, torch.Generator().manual_seed(3), w)
    assert (r.centres.abs() < 50).all(), "a zero-weight point became a centre or moved one"
    assert (r.counts.sum(-1) == 200).all()
    for b in range(2):
        for k in range(5):
            members = (r.labels[b] == k) & (w[b] > 0)
            torch.testing.assert_close(r.centres[b, k], far[b, members].mean(0), atol=1e-5, rtol=1e-5)


def test_lane_distance_is_the_worst_point_to_the_nearest_real_pose():
    enc = lanes([0.0, 3.5])
    samples = torch.stack([straight(0.0, 1, 0)[0], straight(1.0, 1, 0)[0], straight(10.0, 1, 0)[0]])[None]
    samples[0, 1, -1, 0] = -2.0  # one point 2 m off the lane at x = 0
    d = lane_distance(samples, enc.node_poses, enc.node_pose_mask, chunk_elems=7)  # many chunks
    assert d.shape == (1, 3)
    assert float(d[0, 0]) < 0.6 and float(d[0, 1]) == pytest.approx(2.0, abs=0.15)
    assert float(d[0, 2]) == pytest.approx(6.5, abs=0.15)  # the padded lane at x = 10 does not count
    empty = lane_distance(samples, enc.node_poses, torch.zeros_like(enc.node_pose_mask))
    assert torch.isinf(empty).all()


def config(**kw) -> SamplingConfig:
    return SamplingConfig(train_samples=1000, eval_samples=1000, num_modes=10, **kw)


def test_the_filter_keeps_every_mode_near_a_lane_and_only_at_evaluation():
    samples = torch.cat([straight(0.0, 600, 1), straight(8.0, 400, 2)])[None]  # 40 % off every lane
    enc = lanes([0.0])
    plain = Clusterer(config()).eval().summarise(samples, torch.Generator().manual_seed(0), enc)
    off = lane_distance(plain.traj, enc.node_poses, enc.node_pose_mask) > 2.0
    assert off.any(), "without the filter some mode must summarise the off-lane samples"
    assert "kept_samples" not in plain.aux

    dec = Clusterer(config(lane_filter_dist=2.0)).eval()
    pred = dec.summarise(samples, torch.Generator().manual_seed(0), enc)
    assert (lane_distance(pred.traj, enc.node_poses, enc.node_pose_mask) <= 2.0).all()
    torch.testing.assert_close(pred.probs.sum(-1), torch.ones(1))
    assert pred.aux["kept_samples"].sum() == 600 and pred.aux["mode_counts"].sum() == 600
    assert pred.samples is samples  # the raw samples stay as they were drawn
    kept, which = pred.aux["kept_samples"][0], pred.aux["sample_modes"][0]
    for k in range(10):  # each mode is the mean of its kept members
        members = samples[0, kept & (which == k)]
        torch.testing.assert_close(pred.traj[0, k], members.mean(0), atol=1e-4, rtol=1e-4)

    dec.train()  # training is the paper's: every sample is clustered
    trained = dec.summarise(samples, torch.Generator().manual_seed(0), enc)
    assert "kept_samples" not in trained.aux and trained.aux["mode_counts"].sum() == 1000


def test_too_few_on_lane_samples_keep_the_nearest_share_and_no_lanes_keep_all():
    offsets = [2.5 + 0.01 * i for i in range(1000)]  # every sample 2.5–12.5 m off the lane
    samples = torch.cat([straight(x, 1, 0, jitter=0.0) for x in offsets])[None]
    enc = lanes([0.0])
    dec = Clusterer(config(lane_filter_dist=2.0, lane_filter_min_keep=0.2)).eval()
    keep = dec.lane_filter(samples, enc)
    assert int(keep.sum()) == 200 and bool(keep[0, :200].all())  # the 200 nearest the lane
    pred = dec.summarise(samples, torch.Generator().manual_seed(0), enc)
    assert (pred.traj[..., 0] < 2.5 + 0.01 * 200 + 0.5).all()

    no_lanes = lanes([])
    assert bool(dec.lane_filter(samples, no_lanes).all())
    with pytest.raises(PluginError, match="lane poses"):
        dec.lane_filter(samples, None)


@pytest.mark.parametrize(
    ("kw", "message"),
    [
        ({"lane_filter_dist": 0.0}, "lane_filter_dist"),
        ({"lane_filter_min_keep": 0.0}, "lane_filter_min_keep"),
    ],
)
def test_bad_filter_options_are_refused(kw, message):
    with pytest.raises(ValueError, match=message):
        config(**kw)


def test_evaluation_can_switch_the_filter_on_for_a_trained_run(tmp_path):
    run = RunConfig(encoder="gat2", decoder="pgp", train_samples=20, eval_samples=20)
    model = build_model(run)
    torch.save({"model": model.state_dict(), "run": run.to_dict()}, tmp_path / "best.pt")
    assert load_model(tmp_path)[0].decoder.config.lane_filter_dist is None  # the paper's default
    loaded, ckpt = load_model(tmp_path, decoder_options=decoder_options(["lane_filter_dist=2"]))
    assert loaded.decoder.config.lane_filter_dist == 2.0 and ckpt["run"]["decoder_options"] == {}
    for name, value in loaded.state_dict().items():
        assert torch.equal(value, model.state_dict()[name])
    with pytest.raises(PluginError, match="lane_filter_dst"):
        load_model(tmp_path, decoder_options={"lane_filter_dst": 2.0})


def test_decoder_option_flags_read_json_values():
    assert decoder_options(["lane_filter_dist=2.5", "ranking=ward", "lane_filter_dist=null"]) == {
        "lane_filter_dist": None,
        "ranking": "ward",
    }
    with pytest.raises(PredzooError, match="NAME=VALUE"):
        decoder_options(["lane_filter_dist"])


def test_reference_clustering_finds_clusters_on_every_third_point_and_averages_all_points():
    # two groups at one speed that split only at their last two points (5.5 and 6 s): the reference's
    # points (0.5, 2, 3.5, 5 s) cannot tell them apart, all 12 points can
    g = torch.Generator().manual_seed(0)
    t = torch.arange(1, 13, dtype=torch.float32) * 0.5
    samples = torch.stack([torch.zeros(200, 12), 4.0 * t.expand(200, 12)], -1)
    samples = samples + 0.05 * torch.randn(200, 12, 2, generator=g)
    samples[100:, 10:, 0] += torch.tensor([6.0, 12.0])
    samples = samples[None]
    full = Clusterer(SamplingConfig(num_modes=2, eval_samples=200)).eval()
    ref = Clusterer(SamplingConfig(num_modes=2, eval_samples=200, clustering="reference")).eval()
    split = full.summarise(samples, torch.Generator().manual_seed(0))
    assert sorted(split.aux["mode_counts"][0].tolist()) == [100, 100]
    merged = ref.summarise(samples, torch.Generator().manual_seed(0))
    labels = merged.aux["sample_modes"][0]
    # a mode is the mean over all 12 points of the samples assigned to it
    for m in range(2):
        members = samples[0, labels == m]
        if len(members):
            torch.testing.assert_close(merged.traj[0, m], members.mean(0))
    group = torch.arange(200) >= 100
    assert not torch.equal(labels == 0, group) and not torch.equal(labels == 1, group)  # blind to it
    assert torch.equal(split.aux["sample_modes"][0] == split.aux["sample_modes"][0][-1], group)
    again = ref.summarise(samples, torch.Generator().manual_seed(0))
    assert torch.equal(again.traj, merged.traj)
    with pytest.raises(ValueError, match="clustering"):
        SamplingConfig(clustering="sklearn")


def test_an_empty_reference_cluster_shows_its_nearest_kept_sample():
    from predzoo.model.kmeans import KMeansResult
    from predzoo.model.sampling_decoder import nearest_members

    points = torch.tensor([[[0.0], [1.0], [5.0]]])  # (1, 3, 1) clustered points
    samples = torch.tensor([[[10.0, 0.0], [11.0, 0.0], [15.0, 0.0]]])  # their full trajectories
    centres = torch.tensor([[[0.2]]])
    km = KMeansResult(labels=torch.zeros(1, 3, dtype=torch.long), centres=centres, counts=torch.ones(1, 1),
                      points=points, weights=torch.tensor([[0.0, 1.0, 1.0]]))  # fmt: skip
    assert nearest_members(km, samples).tolist() == [[[11.0, 0.0]]]  # not the filtered-out first sample
    km.weights = None
    assert nearest_members(km, samples).tolist() == [[[10.0, 0.0]]]
