"""The MultiPath head: the Prediction contract, gradients, seeding, learning on the fixture, K-means anchors
that are a Lloyd fixed point, the closest-anchor assignment of the loss, and anchors kept by checkpoints."""

from __future__ import annotations

import dataclasses

import numpy as np
import pytest
import torch
import torch.nn.functional as F
from predzoo_plugins.decoders.multipath import MultiPathConfig, MultiPathDecoder

from predzoo.checkpoints import load_weights, read_plain, save_atomic
from predzoo.data.batch import Batch, collate
from predzoo.data.dataset import CacheDataset
from predzoo.errors import PluginError
from predzoo.model import Predictor
from predzoo.model.sampling_decoder import displacement
from predzoo.model.types import Prediction, Targets
from predzoo.options import config_dict
from predzoo.registry import DecoderPreset, build_predictor, load_presets
from predzoo.testing import adam_steps, random_batch_samples
from predzoo.training.priors import training_futures

# the preset is not in registry.toml yet: add it here with the plugin's defaults, as the block proposed
# for registry.toml does
_BASE = load_presets()
PRESETS = dataclasses.replace(
    _BASE,
    decoders={
        **_BASE.decoders,
        "multipath": DecoderPreset(
            "multipath", "multipath", config_dict(MultiPathConfig()), "MultiPath: K-means anchors"
        ),
    },
)


def make_model(seed: int = 0, **options) -> Predictor:
    torch.manual_seed(seed)
    return build_predictor("gat2", "multipath", registry=PRESETS, **options)


def random_futures(seed: int, n: int = 600, steps: int = 12) -> np.ndarray:
    """(n, steps, 2) float32 smooth random-walk futures of a few metres per step, like driving."""
    rng = np.random.default_rng(seed)
    start = rng.normal([0.0, 4.0], [1.5, 3.0], size=(n, 1, 2))
    velocity = start + rng.normal(0.0, 0.3, (n, steps, 2)).cumsum(1)
    return velocity.cumsum(1).astype(np.float32)


@pytest.fixture(scope="module")
def batch() -> Batch:
    return collate([*random_batch_samples(0, 3), *random_batch_samples(1, 1, num_agents=3, depth=2)])


def check_prediction(pred: Prediction, b: int) -> None:
    assert pred.traj.shape == (b, 10, 12, 2) and pred.probs.shape == (b, 10)
    assert torch.isfinite(pred.traj).all() and torch.isfinite(pred.probs).all()
    torch.testing.assert_close(pred.probs.sum(-1), torch.ones(b))
    assert (pred.probs >= 0).all() and (pred.probs[:, :-1] >= pred.probs[:, 1:]).all()
    # the modes are the 10 most likely of all anchors, their probabilities renormalised over those 10
    logits, means = pred.aux["logits"], pred.aux["means"]
    top = logits.topk(10, dim=-1).indices
    torch.testing.assert_close(pred.traj, means[torch.arange(b)[:, None], top])
    full = logits.softmax(-1).gather(1, top)
    torch.testing.assert_close(pred.probs, full / full.sum(-1, keepdim=True))


def test_forward_contract_before_and_after_priors(batch):
    model = make_model().train()
    assert torch.equal(model.decoder.anchors, torch.zeros(64, 12, 2))  # unfitted
    pred = model(batch)
    check_prediction(pred, batch.size)
    losses = model.loss(batch, pred)
    assert all(v.ndim == 0 and torch.isfinite(v) for v in losses.values())

    model.decoder.set_priors(model.decoder.fit_priors(random_futures(0), seed=0))
    fitted = model(batch)
    check_prediction(fitted, batch.size)
    assert all(torch.isfinite(v) for v in model.loss(batch, fitted).values())
    # the same network weights: every anchor's mean moved by exactly its anchor
    torch.testing.assert_close(
        fitted.aux["means"] - pred.aux["means"], model.decoder.anchors.expand(4, -1, -1, -1)
    )


def test_gradients_reach_the_encoder(batch):
    model = make_model().train()
    model.decoder.set_priors(model.decoder.fit_priors(random_futures(0), seed=0))
    model.loss(batch, model(batch))["total"].backward()
    encoder_grads = [p.grad for p in model.encoder.parameters() if p.grad is not None]
    assert encoder_grads and any(g.abs().sum() > 0 for g in encoder_grads)
    for head in (model.decoder.logit_head, model.decoder.offset_head, model.decoder.scale_head):
        assert head.weight.grad is not None and head.weight.grad.abs().sum() > 0
    assert model.decoder.anchors.grad is None  # anchors are fixed, not learned


def test_same_seed_same_priors_and_same_output(batch):
    futures = random_futures(1)
    decoder = make_model().decoder
    first = decoder.fit_priors(futures, seed=7)
    again = decoder.fit_priors(futures, seed=7)
    assert first.keys() == {"anchors"} and first["anchors"].shape == (64, 12, 2)
    assert first["anchors"].dtype == np.float32
    assert np.array_equal(first["anchors"], again["anchors"])
    assert not np.array_equal(first["anchors"], decoder.fit_priors(futures, seed=8)["anchors"])

    a, b = make_model(seed=3).train(), make_model(seed=3).train()
    for model in (a, b):
        model.decoder.set_priors(first)
    pa, pb = a(batch), b(batch)
    assert torch.equal(pa.traj, pb.traj) and torch.equal(pa.probs, pb.probs)
    assert torch.equal(a.loss(batch, pa)["total"], b.loss(batch, pb)["total"])


def test_learns_the_fixture_targets(fixture_caches):
    train = CacheDataset(fixture_caches[0])
    model = make_model(num_anchors=16).train()
    # fitted on the whole training split, as the trainer does (85 futures, 54 distinct: 16 anchors)
    model.decoder.set_priors(model.decoder.fit_priors(training_futures(train, len(train)), seed=0))
    batch = collate([train[i] for i in range(16)])

    def min_ade_10() -> float:
        pred = model.predict(batch)
        return float(displacement(pred.traj, batch.target_future).min(-1).values.mean())

    before = min_ade_10()
    losses = adam_steps(model, batch, lr=1e-3)
    after = min_ade_10()
    assert losses[-1] < losses[0] - 0.5 * abs(losses[0]), f"loss {losses[0]:.2f} -> {losses[-1]:.2f}"
    assert after < 0.7 * before, f"minADE_10 {before:.3f} -> {after:.3f}"


@pytest.mark.parametrize("source", ["fixture", "random"])
def test_anchors_are_a_lloyd_fixed_point(source, fixture_caches):
    if source == "fixture":
        train = CacheDataset(fixture_caches[0])
        futures, k = training_futures(train, len(train)), 16
    else:
        futures, k = random_futures(2), 64
    decoder = MultiPathDecoder(MultiPathConfig(num_anchors=k))
    anchors = decoder.fit_priors(futures, seed=0)["anchors"].astype(np.float64).reshape(k, -1)
    points = futures.astype(np.float64).reshape(len(futures), -1)
    labels = ((points[:, None] - anchors[None]) ** 2).sum(-1).argmin(-1)
    counts = np.bincount(labels, minlength=k)
    assert (counts > 0).all(), "every anchor holds training futures"
    for j in range(k):
        np.testing.assert_allclose(anchors[j], points[labels == j].mean(0), atol=1e-4, err_msg=f"anchor {j}")
    assert (counts[:-1] >= counts[1:]).all()  # most populated first
    assert len(np.unique(anchors.round(3), axis=0)) == k  # distinct, not a degenerate fit


def test_fit_priors_checks_its_input():
    decoder = MultiPathDecoder(MultiPathConfig(num_anchors=64))
    with pytest.raises(ValueError, match="64 anchors need at least as many training futures, got 63"):
        decoder.fit_priors(random_futures(0, n=63), seed=0)
    with pytest.raises(ValueError, match=r"\(N, 12, 2\)"):
        decoder.fit_priors(random_futures(0, steps=6), seed=0)
    bad = random_futures(0)
    bad[3, 4, 1] = np.nan
    with pytest.raises(ValueError, match="non-finite"):
        decoder.fit_priors(bad, seed=0)
    with pytest.raises(PluginError, match="num_modes"):
        MultiPathDecoder(MultiPathConfig(num_anchors=8))


def test_loss_trains_the_anchor_closest_to_the_ground_truth(batch):
    model = make_model(num_anchors=12).train()
    decoder = model.decoder
    decoder.set_priors(decoder.fit_priors(random_futures(3), seed=0))
    anchors = decoder.anchors
    # each ground truth lies near one chosen anchor, so the assignment is known
    chosen = torch.tensor([5, 0, 11, 5])
    future = anchors[chosen] + 0.05 * torch.randn(4, 12, 2, generator=torch.Generator().manual_seed(0))
    assert torch.equal(decoder.closest_anchor(future), chosen)
    targets = Targets(future=future, gt_node_seq=batch.gt_node_seq, gt_edges=batch.gt_edges)
    pred = model(batch)
    losses = decoder.loss(pred, targets)
    torch.testing.assert_close(losses["cls"], F.cross_entropy(pred.aux["logits"], chosen))
    # the NLL is that of the chosen anchor's own Gaussians, per step and coordinate
    rows = torch.arange(4)
    mean, log_sigma = pred.aux["means"][rows, chosen], pred.aux["log_sigma"][rows, chosen]
    normal = torch.distributions.Normal(mean, log_sigma.exp())
    torch.testing.assert_close(losses["nll"], -normal.log_prob(future).sum((1, 2)).mean())
    config = decoder.config
    assert (pred.aux["log_sigma"] >= config.log_sigma_min).all()
    assert (pred.aux["log_sigma"] <= config.log_sigma_max).all()


def test_checkpoint_round_trip_keeps_the_anchors(batch, tmp_path):
    fitted = make_model(seed=0).eval()
    fitted.decoder.set_priors(fitted.decoder.fit_priors(random_futures(4), seed=0))
    save_atomic({"model": fitted.state_dict()}, tmp_path / "last.pt")
    state = read_plain(tmp_path / "last.pt")["model"]
    assert "decoder.anchors" in state

    fresh = make_model(seed=1).eval()
    assert not torch.equal(fresh.decoder.anchors, fitted.decoder.anchors)
    load_weights(fresh, state, tmp_path / "last.pt")
    for (name, mine), (_, theirs) in zip(fresh.named_buffers(), fitted.named_buffers(), strict=True):
        assert torch.equal(mine, theirs), name
    assert torch.equal(fresh.predict(batch).traj, fitted.predict(batch).traj)
