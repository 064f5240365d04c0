"""The CoverNet head: the Prediction contract before and after fitting, gradients, determinism, learning
on fixture targets, the greedy ε cover's properties, and checkpoints carrying the trajectory set."""

from __future__ import annotations

import warnings
from pathlib import Path

import numpy as np
import pytest
import torch
from predzoo_plugins.decoders.covernet import CoverNetConfig, CoverNetDecoder, default_set, greedy_cover

from predzoo.data.batch import collate
from predzoo.data.dataset import CacheDataset
from predzoo.errors import PluginError
from predzoo.model import Predictor
from predzoo.model.sampling_decoder import displacement
from predzoo.model.types import Targets
from predzoo.registry import Presets, build_predictor, load_presets, registry_path
from predzoo.testing import adam_steps, random_batch_samples
from predzoo.training.priors import training_futures


@pytest.fixture(scope="module")
def presets() -> Presets:
    """The project's registry, with its CoverNet presets, parsed and checked by the real loader."""
    return load_presets(registry_path())


def make_model(presets: Presets, seed: int = 0, **options: object) -> Predictor:
    torch.manual_seed(seed)
    return build_predictor("gat2", "covernet", registry=presets, **options)


@pytest.fixture(scope="module")
def batch():
    return collate([*random_batch_samples(0, 2), *random_batch_samples(1, 1, num_agents=3, depth=2)])


@pytest.fixture(scope="module")
def train_futures(fixture_caches: tuple[Path, Path]) -> np.ndarray:
    """All (85) training futures of the fixture, as the trainer hands them to ``fit_priors``."""
    train_set = CacheDataset(fixture_caches[0])
    return training_futures(train_set, len(train_set))


def brute_max_step(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    """``(n, m)`` max-over-steps L2 distance, the plain broadcast way (independent of the plugin's)."""
    return np.linalg.norm(a[:, None].astype(np.float64) - b[None].astype(np.float64), axis=-1).max(-1)


def check_prediction(pred, b: int, k: int = 10) -> None:
    assert pred.traj.shape == (b, k, 12, 2) and pred.probs.shape == (b, k)
    assert torch.isfinite(pred.traj).all() and torch.isfinite(pred.probs).all()
    torch.testing.assert_close(pred.probs.sum(-1), torch.ones(b))
    assert (pred.probs >= 0).all() and (pred.probs[:, :-1] >= pred.probs[:, 1:]).all()


def test_forward_contract_before_and_after_fitting(presets, batch, train_futures):
    model = make_model(presets).train()
    dec = model.decoder
    assert dec.set_size == 10  # the stand-in set: exactly K valid members
    pred = model(batch)
    check_prediction(pred, batch.size)
    # before fitting the modes are the stand-in fan, each member once
    members = dec.trajectory_set[:10]
    for row in pred.traj:  # a permutation of the ten stand-in members
        hits = (row[:, None] == members[None]).flatten(2).all(-1)
        assert (hits.sum(0) == 1).all() and (hits.sum(1) == 1).all()
    assert torch.isfinite(model.loss(batch, pred)["total"])

    dec.set_priors(dec.fit_priors(train_futures, seed=0))
    assert dec.set_size == 27  # the fixture's ε = 4 m cover
    pred = model(batch)
    check_prediction(pred, batch.size)
    valid = dec.trajectory_set[dec.set_mask]
    for row in pred.traj:  # every mode is a distinct member of the fitted set
        idx = [int(torch.nonzero((valid == t).flatten(1).all(-1))[0]) for t in row]
        assert len(set(idx)) == 10
    losses = model.loss(batch, pred)
    assert set(losses) == {"cls", "set_ade", "total"}
    assert all(v.ndim == 0 and torch.isfinite(v) for v in losses.values())


def test_probs_are_the_top_k_logits_renormalised(presets, batch, train_futures):
    model = make_model(presets, max_set_size=64).eval()
    model.decoder.set_priors(model.decoder.fit_priors(train_futures, seed=0))
    pred = model(batch)
    logits = pred.aux["logits"]
    assert torch.isinf(logits[:, ~model.decoder.set_mask]).all()  # unfilled members can never be chosen
    top, index = logits.topk(10, dim=-1)
    torch.testing.assert_close(pred.probs, top.softmax(-1))
    torch.testing.assert_close(pred.traj, model.decoder.trajectory_set[index])


def test_loss_is_cross_entropy_to_the_closest_member(presets, batch, train_futures):
    for distance in ("mean", "max"):
        model = make_model(presets, target_distance=distance).train()
        dec = model.decoder
        dec.set_priors(dec.fit_priors(train_futures, seed=0))
        pred = model(batch)
        # ground truths: two exact members and one slightly moved member
        future = dec.trajectory_set[[3, 11, 20]].clone()
        future[2] += 0.1
        targets = Targets(future=future, gt_node_seq=batch.gt_node_seq, gt_edges=batch.gt_edges)
        losses = dec.loss(pred, targets)
        expected = torch.nn.functional.cross_entropy(pred.aux["logits"], torch.tensor([3, 11, 20]))
        torch.testing.assert_close(losses["total"], expected)
        torch.testing.assert_close(losses["set_ade"], torch.tensor(0.1 * 2**0.5 / 3))


def test_target_distance_picks_mean_or_max_closest(presets):
    """A ground truth with one outlying step: member 0 is closer on average, member 1 at every step."""
    future = torch.zeros(1, 12, 2)
    future[0, -1, 0] = 3.0
    priors = {"trajectory_set": np.zeros((2048, 12, 2), np.float32), "set_mask": np.zeros(2048, bool)}
    priors["trajectory_set"][1] = future[0].numpy() + np.array([0.0, 1.0], np.float32)
    priors["set_mask"][:2] = True
    for distance, expected in (("mean", 0), ("max", 1)):
        dec = make_model(presets, target_distance=distance).decoder
        dec.set_priors(priors)
        assert int(dec.target_members(future)[0]) == expected, distance


def test_gradients_reach_the_encoder(presets, batch):
    model = make_model(presets).train()
    model.loss(batch, model(batch))["total"].backward()
    enc_grads = [p.grad for p in model.encoder.parameters() if p.grad is not None]
    assert enc_grads and any(g.abs().sum() > 0 for g in enc_grads)
    assert all(torch.isfinite(p.grad).all() for p in model.parameters() if p.grad is not None)
    assert model.decoder.logit_head.weight.grad.abs().sum() > 0


def test_same_seed_same_priors_and_same_outputs(presets, batch, train_futures):
    a, b = make_model(presets, seed=5), make_model(presets, seed=5)
    pa, pb = a.decoder.fit_priors(train_futures, seed=3), b.decoder.fit_priors(train_futures.copy(), seed=3)
    assert pa.keys() == pb.keys() == {"trajectory_set", "set_mask"}
    for name in pa:
        assert pa[name].shape == tuple(getattr(a.decoder, name).shape)
        assert np.array_equal(pa[name], pb[name]), name
    a.decoder.set_priors(pa)
    b.decoder.set_priors(pb)
    outa, outb = a.eval()(batch), b.eval()(batch)
    assert torch.equal(outa.traj, outb.traj) and torch.equal(outa.probs, outb.probs)
    assert torch.equal(a.loss(batch, outa)["total"], b.loss(batch, outb)["total"])
    # the greedy has no randomness: another seed gives the same set
    pc = a.decoder.fit_priors(train_futures, seed=4)
    assert all(np.array_equal(pa[n], pc[n]) for n in pa)


def min_ade(traj: torch.Tensor, future: torch.Tensor) -> float:
    return float(displacement(traj, future).min(-1).values.mean())


def test_learns_to_rank_the_right_members(presets, fixture_caches, train_futures):
    train_set = CacheDataset(fixture_caches[0])
    picks = np.linspace(0, len(train_set) - 1, 16).round().astype(int)
    batch = collate([train_set[int(i)] for i in picks])
    model = make_model(presets, seed=1).train()
    model.decoder.set_priors(model.decoder.fit_priors(train_futures, seed=0))
    before_ade = min_ade(model.predict(batch).traj, batch.target_future)
    losses = adam_steps(model, batch, lr=3e-3)
    after = model.predict(batch)
    after_ade = min_ade(after.traj, batch.target_future)
    assert losses[-1] < 0.3 * losses[0], losses[::10]
    assert after_ade < 0.7 * before_ade, (before_ade, after_ade)
    # the target member (the closest under the loss's distance) is now among the top K for every target
    best = model.decoder.target_members(batch.target_future)
    chosen = model.decoder.trajectory_set[best]
    assert all(any(torch.equal(m, c) for m in modes) for modes, c in zip(after.traj, chosen, strict=True))


@pytest.mark.parametrize("epsilon", [2.0, 4.0, 8.0])
def test_the_set_is_an_epsilon_cover_made_of_training_futures(presets, train_futures, epsilon):
    dec = make_model(presets, epsilon=epsilon).decoder
    priors = dec.fit_priors(train_futures, seed=0)
    members = priors["trajectory_set"][priors["set_mask"]]
    assert not priors["set_mask"][len(members) :].any()  # valid members come first
    assert (priors["trajectory_set"][len(members) :] == 0).all()
    # every training future is within ε of some member
    dist = brute_max_step(train_futures, members)
    assert (dist.min(1) <= epsilon).all(), dist.min(1).max()
    # every member is one of the training futures, and no future is picked twice
    same = (members[:, None] == train_futures[None]).reshape(len(members), len(train_futures), -1).all(-1)
    assert same.any(1).all()
    assert len(np.unique(members.reshape(len(members), -1), axis=0)) == len(members)
    # greedy: the first member covers the most futures
    cover_counts = (brute_max_step(train_futures, train_futures) <= epsilon).sum(1)
    assert (brute_max_step(members[:1], train_futures) <= epsilon).sum() == cover_counts.max()


def test_smaller_epsilon_gives_a_set_at_least_as_large(presets, train_futures):
    sizes = [
        int(make_model(presets, epsilon=e).decoder.fit_priors(train_futures, seed=0)["set_mask"].sum())
        for e in (8.0, 4.0, 2.0, 1.0)
    ]
    assert sizes == sorted(sizes) and sizes[0] < sizes[-1], sizes
    assert sizes[0] >= 10


def test_greedy_cover_on_known_clusters():
    """Three tight bundles (20, 10 and 5 futures) far apart: the ε cover is one member per bundle, the
    biggest bundle first."""
    rng = np.random.default_rng(0)
    base = np.zeros((3, 12, 2))
    base[:, :, 1] = np.arange(1, 13) * np.array([[0.0], [1.0], [3.0]])
    base[:, :, 0] = np.array([[0.0], [20.0], [-20.0]])
    sizes = [5, 20, 10]
    futures = np.concatenate([b + rng.normal(0, 0.1, (n, 12, 2)) for b, n in zip(base, sizes, strict=True)])
    chosen, left = greedy_cover(futures.astype(np.float32), 1.0)
    assert left == 0 and len(chosen) == 3
    assert [int(np.searchsorted(np.cumsum(sizes), i, side="right")) for i in chosen] == [1, 2, 0]


def test_a_cover_too_large_for_the_buffer_keeps_the_greedy_prefix_and_warns(presets, train_futures):
    full = make_model(presets, epsilon=1.0).decoder.fit_priors(train_futures, seed=0)
    assert full["set_mask"].sum() > 12
    small = make_model(presets, epsilon=1.0, max_set_size=12).decoder
    with pytest.warns(RuntimeWarning, match="max_set_size = 12"):
        priors = small.fit_priors(train_futures, seed=0)
    assert priors["set_mask"].all() and priors["trajectory_set"].shape == (12, 12, 2)
    assert np.array_equal(priors["trajectory_set"], full["trajectory_set"][:12])


def test_a_cover_smaller_than_k_is_padded_with_the_farthest_futures(presets, train_futures):
    dec = make_model(presets, epsilon=200.0).decoder
    with warnings.catch_warnings():
        warnings.simplefilter("error")
        priors = dec.fit_priors(train_futures, seed=0)
    members = priors["trajectory_set"][priors["set_mask"]]
    assert len(members) == 10  # one member covers all; nine farthest-point additions make up K
    assert len(np.unique(members.reshape(10, -1), axis=0)) == 10
    # the second member is the training future farthest from the first
    assert brute_max_step(members[1:2], members[:1])[0, 0] == brute_max_step(train_futures, members[:1]).max()


def test_fewer_futures_than_k_still_give_a_valid_prediction(presets, batch, train_futures):
    model = make_model(presets).eval()
    model.decoder.set_priors(model.decoder.fit_priors(train_futures[:4], seed=0))
    assert model.decoder.set_size == 4
    pred = model(batch)
    check_prediction(pred, batch.size)
    assert (pred.probs[:, 4:] == 0).all()


def test_checkpoint_round_trip_keeps_the_set(presets, batch, train_futures):
    fitted = make_model(presets, seed=2).eval()
    fitted.decoder.set_priors(fitted.decoder.fit_priors(train_futures, seed=0))
    state = {k: v.clone() for k, v in fitted.state_dict().items()}
    assert "decoder.trajectory_set" in state and "decoder.set_mask" in state
    fresh = make_model(presets, seed=9).eval()
    assert not torch.equal(fresh.decoder.set_mask, fitted.decoder.set_mask)
    fresh.load_state_dict(state)
    assert torch.equal(fresh.decoder.trajectory_set, fitted.decoder.trajectory_set)
    assert torch.equal(fresh.decoder.set_mask, fitted.decoder.set_mask)
    pa, pb = fitted(batch), fresh(batch)
    assert torch.equal(pa.traj, pb.traj) and torch.equal(pa.probs, pb.probs)


def test_config_and_futures_are_checked(presets, train_futures):
    with pytest.raises(PluginError, match="max_set_size"):
        make_model(presets, max_set_size=5)
    with pytest.raises(PluginError, match="epsilon"):
        make_model(presets, epsilon=0.0)
    with pytest.raises(PluginError, match="target_distance"):
        make_model(presets, target_distance="median")
    dec = CoverNetDecoder(CoverNetConfig())
    with pytest.raises(ValueError, match="shape"):
        dec.fit_priors(train_futures[:, :6], seed=0)
    bad = train_futures.copy()
    bad[0, 3, 1] = np.nan
    with pytest.raises(ValueError, match="non-finite"):
        dec.fit_priors(bad, seed=0)
    with pytest.raises(ValueError, match="shape"):
        dec.set_priors({"trajectory_set": np.zeros((10, 12, 2), np.float32)})


def test_stand_in_set_is_a_fan_about_the_heading():
    fan = default_set(10, 12)
    assert (fan[0] == 0).all()
    ends = fan[1:, -1]
    torch.testing.assert_close(ends.norm(dim=-1), torch.full((9,), 30.0))
    assert (ends[:, 1] > 0).all() and torch.allclose(ends[:, 0], -ends.flip(0)[:, 0], atol=1e-5)
