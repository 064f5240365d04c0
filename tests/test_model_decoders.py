"""Every encoder preset × decoder preset, the Prediction contract, overfitting, stages, determinism."""

from __future__ import annotations

import pytest
import torch

from predzoo.data.batch import collate
from predzoo.errors import PluginError
from predzoo.model import Predictor
from predzoo.model.policy import END
from predzoo.registry import build_predictor, load_presets
from predzoo.testing import random_batch_samples

PRESETS = load_presets()
SAMPLING = {"pgp", "traversal_only", "lv_only", "goals_lv"}
TRAVERSING = {"pgp", "traversal_only"}


def small_model(encoder: str, decoder: str, seed: int = 0, **options) -> Predictor:
    """A preset model with few samples, so the suite stays fast."""
    torch.manual_seed(seed)
    if decoder in SAMPLING:
        options = {"train_samples": 40, "eval_samples": 40, **options}
    return build_predictor(encoder, decoder, registry=PRESETS, **options)


@pytest.fixture(scope="module")
def batch():
    return collate([*random_batch_samples(0, 2), *random_batch_samples(1, 1, num_agents=3, depth=2)])


def check_prediction(pred, batch, decoder: str) -> None:
    b = batch.size
    k = pred.num_modes
    assert pred.traj.shape == (b, k, 12, 2) and pred.probs.shape == (b, k)
    torch.testing.assert_close(pred.probs.sum(-1), torch.ones(b))
    assert (pred.probs >= 0).all() and (pred.probs[:, :-1] >= pred.probs[:, 1:]).all()  # most likely first
    assert torch.isfinite(pred.traj).all()
    if decoder in SAMPLING:
        assert pred.samples.shape[:2] == (b, 40) and pred.samples.shape[2:] == (12, 2)
    if decoder in TRAVERSING:
        trav = pred.traversals
        assert trav.shape == (b, 40, 15) and ((trav >= -1) & (trav < batch.max_nodes)).all()


@pytest.mark.parametrize("decoder", sorted(PRESETS.decoders))
@pytest.mark.parametrize("encoder", list(PRESETS.encoders))
def test_every_combination_runs_forward_and_backward(encoder, decoder, batch):
    model = small_model(encoder, decoder).train()
    pred = model(batch, generator=torch.Generator().manual_seed(0))
    check_prediction(pred, batch, decoder)
    losses = model.loss(batch, pred)
    assert "total" in losses and all(v.ndim == 0 and torch.isfinite(v) for v in losses.values())
    losses["total"].backward()
    grads = [p.grad for p in model.parameters() if p.grad is not None]
    assert grads and all(torch.isfinite(g).all() for g in grads)
    assert any(g.abs().sum() > 0 for g in grads)


@pytest.mark.parametrize("decoder", sorted(PRESETS.decoders))
def test_each_decoder_overfits_a_small_batch(decoder):
    batch = collate(random_batch_samples(5, 4))
    model = (
        small_model("gat1", decoder, train_samples=30, eval_samples=30)
        if decoder in SAMPLING
        else small_model("gat1", decoder)
    )
    model.set_stage("pretrain")
    opt = torch.optim.Adam(model.parameters(), lr=5e-3)
    first = None
    for step in range(120):
        pred = model(batch, generator=torch.Generator().manual_seed(step))
        loss = model.loss(batch, pred)["total"]
        first = float(loss.detach()) if first is None else first
        opt.zero_grad()
        loss.backward()
        opt.step()
        if float(loss) < 0.5 * first:
            break
    assert float(loss) < 0.5 * first, f"{decoder}: {first:.3f} -> {float(loss):.3f}"


def test_same_seed_same_prediction_other_seed_other_samples(batch):
    a = small_model("gat2", "pgp", seed=3).eval()
    b = small_model("gat2", "pgp", seed=3).eval()
    pa = a(batch, generator=torch.Generator().manual_seed(11))
    pb = b(batch, generator=torch.Generator().manual_seed(11))
    for field in ("traj", "probs", "samples", "traversals"):
        assert torch.equal(getattr(pa, field), getattr(pb, field)), field
    pc = a(batch, generator=torch.Generator().manual_seed(12))
    assert not torch.equal(pa.samples, pc.samples)


def test_pretrain_decodes_along_the_ground_truth(batch):
    model = small_model("gat2", "pgp").set_stage("pretrain").train()
    trav = model(batch, generator=torch.Generator().manual_seed(0)).traversals
    g = batch.gt_node_seq.shape[1]
    for i in range(batch.size):
        expected = batch.gt_node_seq[i]
        assert (trav[i, :, :g] == expected).all() and (trav[i, :, g:] == END).all()
    # in eval mode, and in the fine-tuning stage, traversals are sampled
    assert not (model.eval()(batch).traversals[:, :, :g] == batch.gt_node_seq[:, None]).all()
    assert not (
        model.set_stage("finetune").train()(batch).traversals[:, :, :g] == batch.gt_node_seq[:, None]
    ).all()


def test_pretrain_goals_lv_uses_the_ground_truth_goal(batch):
    model = small_model("gat2", "goals_lv").set_stage("pretrain").train()
    goals = model(batch, generator=torch.Generator().manual_seed(0)).aux["goals"]
    end_edges = batch.gt_edges[batch.gt_edges[:, 2] < 0]
    for bi, u, _ in end_edges.tolist():
        assert (goals[bi] == u).all()


def test_predict_is_eval_and_no_grad(batch):
    model = small_model("gat2", "pgp").train()
    pred = model.predict(batch, generator=torch.Generator().manual_seed(0))
    assert model.training and not pred.traj.requires_grad
    check_prediction(pred, batch, "pgp")


def test_traversal_only_samples_coincide_per_traversal(batch):
    model = small_model("gat2", "traversal_only").eval()
    pred = model(batch, generator=torch.Generator().manual_seed(0))
    t, s = pred.traversals[0], pred.samples[0]
    same = (t[:, None] == t[None]).all(-1)
    close = torch.isclose(s[:, None], s[None], atol=1e-5).flatten(2).all(-1)
    assert torch.equal(same, close)


def test_stage_and_options_are_checked():
    with pytest.raises(PluginError, match="stage"):
        small_model("gat2", "mtp").set_stage("warmup")
    with pytest.raises(PluginError, match="num_sample"):
        build_predictor("gat2", "pgp", registry=PRESETS, num_sample=3)
    with pytest.raises(PluginError, match="train_samples"):
        build_predictor("gat2", "pgp", registry=PRESETS, train_samples="many")


def test_reference_sizes():
    model = build_predictor("gat2", "pgp", registry=PRESETS)
    policy = model.decoder.policy
    assert policy.edge_mlp.head.linear.in_features == 98  # [h_motion, h_u, h_v, one-hot type]
    assert model.decoder.attention.num_heads == 32 and model.decoder.attention.embed_dim == 128
    assert model.decoder.trajectory.head.linear.in_features == 32 + 128 + 5
    assert (
        model.decoder.config.train_samples == 200
        and model.decoder.config.eval_samples == 1000
        and model.decoder.config.num_modes == 10
    )
    assert 80_000 < model.num_parameters() < 90_000


@pytest.mark.parametrize("decoder", ["pgp", "goals_lv"])
def test_padding_and_masked_agents_do_not_change_predictions(decoder):
    import dataclasses

    samples = [*random_batch_samples(0, 1, num_agents=5), *random_batch_samples(1, 1, num_agents=1, depth=2)]
    batch = collate(samples)
    model = small_model("gat2", decoder).eval()
    agents = batch.agent_hist.clone()
    agents[~batch.agent_hist_mask] = 99.0  # padded agents and an agent's steps before its track began
    nodes = batch.node_feats.clone()
    nodes[~batch.node_pose_mask] = -42.0  # padded nodes and padding poses
    changed = dataclasses.replace(batch, agent_hist=agents, node_feats=nodes)
    a = model(batch, generator=torch.Generator().manual_seed(0))
    b = model(changed, generator=torch.Generator().manual_seed(0))
    assert torch.equal(a.traj, b.traj) and torch.equal(a.probs, b.probs) and torch.equal(a.samples, b.samples)
