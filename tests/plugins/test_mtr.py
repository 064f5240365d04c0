"""The MTR decoder plugin: the Prediction contract, gradients, determinism, learning, its intention
points, positive-query assignment and NMS, and priors surviving a checkpoint."""

from __future__ import annotations

import dataclasses
import math
import time

import numpy as np
import pytest
import torch
import torch.nn.functional as F
from predzoo_plugins.decoders import mtr
from predzoo_plugins.decoders.mtr import (
    LocalCrossAttention,
    MTRDecoder,
    default_intention_points,
    nearest_query,
    nms_select,
)

from predzoo import Prediction, Targets
from predzoo.checkpoints import load_weights, read_plain, save_atomic
from predzoo.data.batch import Batch, collate
from predzoo.data.dataset import CacheDataset
from predzoo.errors import PluginError
from predzoo.model import Predictor
from predzoo.model.encoder import Encoder, EncoderConfig
from predzoo.model.sampling_decoder import displacement
from predzoo.registry import get_graph_layer_cls, list_decoders
from predzoo.testing import adam_steps, random_batch_samples

#: the full PGP encoder, as the ``gat2`` preset (its defaults): built here, not read from registry.toml,
#: so these tests do not depend on whether (or how) the file has an ``mtr`` preset yet
GAT2 = EncoderConfig(graph_layer="gat", num_layers=2, graph_layer_options={"heads": 1})


def mtr_model(seed: int = 0, **options: object) -> Predictor:
    """gat2 encoder + the MTR decoder with the plugin's defaults overridden by ``options`` (checked)."""
    torch.manual_seed(seed)
    encoder = Encoder(GAT2, get_graph_layer_cls("gat"))
    return Predictor(encoder, MTRDecoder(MTRDecoder.make_config(**options), encoder.dims))


def fan_futures(n: int, seed: int) -> np.ndarray:
    """``(n, 12, 2)`` float32 straight-line futures to endpoints spread over a fan ahead of the target."""
    rng = np.random.default_rng(seed)
    ends = rng.uniform([-25.0, 0.0], [25.0, 60.0], (n, 2))
    ramp = np.arange(1, 13)[:, None] / 12.0
    return (ramp[None] * ends[:, None]).astype(np.float32)


def fitted(model: Predictor, futures: np.ndarray, seed: int = 0) -> Predictor:
    model.decoder.set_priors(model.decoder.fit_priors(futures, seed=seed))
    return model


def min_ade(model: Predictor, batch: Batch, k: int = 10) -> float:
    pred = model.predict(batch)
    return float(displacement(pred.traj[:, :k], batch.target_future).min(-1).values.mean())


@pytest.fixture(scope="module")
def batch() -> Batch:
    """Graphs of 32 nodes (more than the 16 a query collects), 8 and 4 (fewer), so padding is exercised."""
    return collate(
        [
            *random_batch_samples(0, 1, depth=5),
            *random_batch_samples(1, 1),
            *random_batch_samples(2, 1, num_agents=3, depth=2),
        ]
    )


def test_the_plugin_is_registered():
    assert "mtr" in list_decoders()
    assert MTRDecoder.learns_priors and not MTRDecoder.teacher_forced


@pytest.mark.parametrize("priors", [False, True])
def test_prediction_contract_before_and_after_priors(batch, priors):
    model = mtr_model().train()
    if priors:
        fitted(model, fan_futures(500, 0))
        assert not torch.equal(model.decoder.intention_points, default_intention_points(64))
    pred = model(batch)
    b = batch.size
    assert pred.traj.shape == (b, 10, 12, 2) and pred.probs.shape == (b, 10)
    assert torch.isfinite(pred.traj).all() and torch.isfinite(pred.probs).all()
    torch.testing.assert_close(pred.probs.sum(-1), torch.ones(b))
    assert (pred.probs >= 0).all() and (pred.probs[:, :-1] >= pred.probs[:, 1:]).all()
    # the modes are distinct queries of the last layer, as they are
    queries = pred.aux["queries"]
    assert all(len(set(row)) == 10 for row in queries.tolist())
    last = pred.aux["means"][-1]
    torch.testing.assert_close(pred.traj, last[torch.arange(b)[:, None], queries], rtol=0, atol=0)
    losses = model.loss(batch, pred)
    assert {"nll", "cls", "total"} <= set(losses)
    assert all(v.ndim == 0 and torch.isfinite(v) for v in losses.values())


def test_gradients_reach_the_encoder_through_motion_and_lane_nodes(batch):
    model = fitted(mtr_model().train(), fan_futures(500, 0))
    enc = model.encoder(batch)
    enc.motion.retain_grad()
    enc.nodes.retain_grad()
    pred = model.decoder(enc)
    model.decoder.loss(pred, Targets.from_batch(batch))["total"].backward()
    assert enc.motion.grad.abs().sum() > 0
    # the local map collection carries gradient into real nodes (padded ones are zero encodings anyway)
    assert enc.nodes.grad[batch.node_mask].abs().sum() > 0
    grads = [p.grad for p in model.encoder.parameters() if p.grad is not None]
    assert grads and all(torch.isfinite(g).all() for g in grads)
    assert any(g.abs().sum() > 0 for g in grads)


def test_same_seed_same_priors_and_outputs(batch):
    futures = fan_futures(4000, 1)
    decoder = mtr_model().decoder
    start = time.perf_counter()
    first = decoder.fit_priors(futures, seed=7)
    assert time.perf_counter() - start < 10.0  # the trainer fits on ~4,000 futures before training
    again = decoder.fit_priors(futures, seed=7)
    other = decoder.fit_priors(futures, seed=8)
    points = first["intention_points"]
    assert set(first) == {"intention_points"} and points.shape == (64, 2) and points.dtype == np.float32
    assert np.array_equal(points, again["intention_points"])
    assert not np.array_equal(points, other["intention_points"])  # the seed drives the k-means++ draws

    a, b = (fitted(mtr_model(seed=3), futures, seed=7).train() for _ in range(2))
    pa, pb = a(batch), b(batch)
    assert torch.equal(pa.traj, pb.traj) and torch.equal(pa.probs, pb.probs)
    assert torch.equal(a.loss(batch, pa)["total"], b.loss(batch, pb)["total"])


def test_learns_the_fixture_targets(fixture_caches):
    """16 fixture targets, intention points fitted on the whole training split, 100 Adam steps.

    A narrower transformer than the default (64 wide) keeps the test at a few seconds; the layers,
    queries, collection and loss are the default's."""
    train = CacheDataset(fixture_caches[0])
    futures = np.stack([train[i].target_future for i in range(len(train))]).astype(np.float32)
    picked = np.linspace(0, len(train) - 1, 16).astype(int)
    batch = collate([train[int(i)] for i in picked])
    model = fitted(mtr_model(d_model=64, ffn_dim=128, num_heads=4), futures)
    before = min_ade(model, batch)
    losses = adam_steps(model, batch, lr=2e-3)
    assert losses[0] > 0 and losses[-1] < 0.25 * losses[0], (losses[0], losses[-1])
    after = min_ade(model, batch)
    assert after < 0.6 * before, (before, after)


def test_intention_points_are_kmeans_centres_of_the_endpoints():
    futures = fan_futures(4000, 2)
    futures[:, :-1] += 100.0  # only the endpoints may matter
    points = torch.from_numpy(mtr_model().decoder.fit_priors(futures, seed=0)["intention_points"])
    ends = torch.from_numpy(futures[:, -1])
    owner = torch.cdist(ends, points).argmin(-1)
    counts = torch.bincount(owner, minlength=64)
    assert (counts > 0).all()
    means = torch.zeros(64, 2).index_add_(0, owner, ends) / counts[:, None]
    torch.testing.assert_close(means, points, rtol=0, atol=1e-4)


def test_few_training_futures_repeat_the_centres():
    futures = fan_futures(5, 3)
    points = mtr_model().decoder.fit_priors(futures, seed=0)["intention_points"]
    assert points.shape == (64, 2)
    assert {tuple(p) for p in points.round(4)} == {tuple(e) for e in futures[:, -1].round(4)}


def test_positive_query_is_the_nearest_intention_point_not_the_best_prediction():
    points = torch.tensor([[0.0, 10.0], [0.0, 30.0], [10.0, 20.0], [-10.0, 20.0]])
    ends = torch.tensor([[1.0, 29.0], [9.0, 21.0], [-4.0, 21.0], [0.0, 0.0]])
    assert nearest_query(points, ends).tolist() == [1, 2, 3, 0]

    decoder = mtr_model(num_queries=4, num_modes=2).decoder
    decoder.set_priors({"intention_points": points.numpy()})
    ramp = torch.arange(1, 13)[:, None] / 12.0
    future = ramp * ends[:2, None]  # (2, 12, 2) straight lines to the first two endpoints
    layers, b, q = 2, 2, 4
    means = torch.zeros(layers, b, q, 12, 2)
    means[:, 0, 3] = future[0]  # query 3 predicts target 0 exactly, but its intention point is far
    means[:, 1, 0] = future[1]
    logits = torch.randn(layers, b, q, generator=torch.Generator().manual_seed(0))
    aux = {
        "means": means,
        "log_sigmas": torch.zeros(layers, b, q, 12, 2),
        "rhos": torch.zeros(layers, b, q, 12),
        "logits": logits,
    }
    pred = Prediction(traj=means[-1, :, :2], probs=torch.full((b, 2), 0.5), aux=aux)
    targets = Targets(
        future=future,
        gt_node_seq=torch.zeros(b, 0, dtype=torch.long),
        gt_edges=torch.zeros(0, 3, dtype=torch.long),
    )
    losses = decoder.loss(pred, targets)
    positive = torch.tensor([1, 2])
    expected_cls = F.cross_entropy(logits.reshape(-1, q), positive.repeat(layers))
    torch.testing.assert_close(losses["cls"], expected_cls)
    # unit Gaussians at the origin for the positives: NLL = Σ_t log 2π + |x_t|² / 2, averaged
    expected_nll = (math.log(2 * math.pi) + 0.5 * future.square().sum(-1)).sum(-1).mean()
    torch.testing.assert_close(losses["nll"], expected_nll)


def test_nms_keeps_no_two_modes_closer_than_nms_dist():
    # 12 sites 10 m apart, each with three queries within 1 m; the near-duplicates outscore other sites
    sites = torch.stack([torch.arange(12.0) * 10.0, torch.zeros(12)], -1)
    jitter = torch.tensor([[0.0, 0.0], [0.6, 0.3], [-0.4, 0.7]])
    ends = (sites[:, None] + jitter[None]).reshape(1, 36, 2)
    site_score = torch.arange(12.0, 0.0, -1.0)  # site 0 best
    logits = (site_score[:, None] - torch.tensor([0.0, 0.1, 0.2])[None]).reshape(1, 36)
    chosen = nms_select(ends, logits, 10, 2.5)
    assert chosen.tolist() == [[3 * i for i in range(10)]]  # the best query of the ten best sites
    kept = ends[0, chosen[0]]
    dist = torch.cdist(kept, kept) + torch.eye(10) * 1e3
    assert (dist > 2.5).all()
    # permuted queries: the same modes, by score
    perm = torch.randperm(36, generator=torch.Generator().manual_seed(0))
    again = nms_select(ends[:, perm], logits[:, perm], 10, 2.5)
    assert perm[again[0]].tolist() == chosen[0].tolist()


def test_nms_fills_up_with_the_best_suppressed_queries():
    # three far-apart sites only: 3 survive, the 7 best suppressed fill up, all sorted by score
    sites = torch.tensor([[0.0, 0.0], [20.0, 0.0], [40.0, 0.0]])
    ends = (sites[:, None] + torch.rand(3, 8, 2, generator=torch.Generator().manual_seed(1))).reshape(
        1, 24, 2
    )
    logits = torch.randn(1, 24, generator=torch.Generator().manual_seed(2))
    chosen = nms_select(ends, logits, 10, 2.5)[0]
    assert len(set(chosen.tolist())) == 10
    assert (logits[0, chosen][:-1] >= logits[0, chosen][1:]).all()
    best_per_site = [int(s * 8 + logits[0, s * 8 : s * 8 + 8].argmax()) for s in range(3)]
    assert set(best_per_site) <= set(chosen.tolist())
    others = sorted(set(range(24)) - set(best_per_site), key=lambda i: -float(logits[0, i]))[:7]
    assert set(chosen.tolist()) == set(best_per_site) | set(others)


def test_local_attention_paths_agree(monkeypatch):
    """The dense-score path (small graphs) and the gathered path (large graphs) are the same attention."""
    torch.manual_seed(0)
    attn = LocalCrossAttention(32, 4)
    query, tokens, pos = torch.randn(2, 5, 32), torch.randn(2, 9, 32), torch.randn(2, 9, 32)
    index = torch.stack([torch.randperm(9)[:4] for _ in range(10)]).view(2, 5, 4)
    mask = torch.rand(2, 5, 4) > 0.3
    mask[0, 0] = False  # a query without any token
    dense = attn(query, tokens, pos, index, mask)
    monkeypatch.setattr(mtr, "DENSE_RATIO", 0)
    gathered = attn(query, tokens, pos, index, mask)
    torch.testing.assert_close(dense, gathered, rtol=0, atol=1e-5)
    torch.testing.assert_close(dense[0, 0], attn.out_proj.bias, rtol=0, atol=1e-6)
    # the same as plain attention over the picked tokens, one query at a time
    b, qi = 1, 2
    keys = index[b, qi][mask[b, qi]]
    qh = attn.q_proj(query[b, qi]).view(4, 8)
    kh = attn.k_proj(tokens[b, keys] + pos[b, keys]).view(-1, 4, 8)
    vh = attn.v_proj(tokens[b, keys]).view(-1, 4, 8)
    w = ((kh * qh).sum(-1) / 8**0.5).softmax(0)  # (M, H)
    plain = attn.out_proj((w[..., None] * vh).sum(0).reshape(32))
    torch.testing.assert_close(dense[b, qi], plain, rtol=0, atol=1e-5)


def test_a_prediction_does_not_depend_on_the_rest_of_the_batch(batch):
    model = fitted(mtr_model(), fan_futures(500, 0)).eval()
    together = model.predict(batch)
    samples = [*random_batch_samples(2, 1, num_agents=3, depth=2)]
    alone = model.predict(collate(samples))
    torch.testing.assert_close(alone.traj[0], together.traj[2], rtol=0, atol=1e-4)
    torch.testing.assert_close(alone.probs[0], together.probs[2], rtol=0, atol=1e-5)


def test_checkpoint_round_trip_keeps_the_priors(tmp_path, batch):
    model = fitted(mtr_model(seed=0), fan_futures(500, 0)).eval()
    save_atomic({"model": model.state_dict()}, tmp_path / "mtr.pt")
    fresh = mtr_model(seed=1).eval()
    assert not torch.equal(fresh.decoder.intention_points, model.decoder.intention_points)
    load_weights(fresh, read_plain(tmp_path / "mtr.pt")["model"], tmp_path / "mtr.pt")
    assert torch.equal(fresh.decoder.intention_points, model.decoder.intention_points)
    assert torch.equal(fresh.predict(batch).traj, model.predict(batch).traj)


def test_options_are_checked():
    with pytest.raises(PluginError, match="num_modes"):
        mtr_model(num_queries=8, num_modes=10)
    with pytest.raises(PluginError, match="num_heads"):
        mtr_model(d_model=100, num_heads=8)
    with pytest.raises(PluginError, match="node_poses"):
        model = mtr_model()
        enc = model.encoder(collate(random_batch_samples(0, 1)))
        model.decoder(dataclasses.replace(enc, node_poses=None))
