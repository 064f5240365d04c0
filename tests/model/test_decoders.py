"""Every encoder preset × decoder preset, the Prediction contract, overfitting, stages, determinism."""

from __future__ import annotations

import pytest
import torch

from predzoo.data.batch import collate
from predzoo.errors import PluginError
from predzoo.model import Predictor
from predzoo.model.layers import ConcatLinear, ConcatMLP, masked_log_softmax, sample_categorical
from predzoo.model.policy import END, sample_traversals
from predzoo.model.sampling_decoder import latent_samples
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
        if float(loss.detach()) < 0.5 * first:
            break
    assert float(loss.detach()) < 0.5 * first, f"{decoder}: {first:.3f} -> {float(loss.detach()):.3f}"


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


def test_concat_linear_sampled_equals_the_layer_on_concatenated_rows():
    torch.manual_seed(0)
    layer = ConcatLinear([3, 4, 2], 6)
    shared, routes, z = torch.randn(2, 3), torch.randn(5, 4), torch.randn(7, 2)
    for x in (shared, routes, z):
        x.requires_grad_(True)
    owner = torch.tensor([0, 0, 1, 1, 1])  # the batch element of each route
    index = torch.tensor([0, 4, 4, 2, 1, 3, 0])  # the route of each sample
    fast = layer.sampled({0: (shared, owner), 1: (routes, None)}, index, {2: z})
    slow = layer(shared[owner[index]], routes[index], z)
    torch.testing.assert_close(fast, slow, rtol=0, atol=1e-5)
    weights = torch.randn_like(slow)
    grads_fast = torch.autograd.grad((fast * weights).sum(), [shared, routes, z, *layer.parameters()])
    grads_slow = torch.autograd.grad((slow * weights).sum(), [shared, routes, z, *layer.parameters()])
    for a, b in zip(grads_fast, grads_slow, strict=True):
        torch.testing.assert_close(a, b, rtol=0, atol=1e-4)
    # the shared sum is the broadcast sum's, digit for digit, whatever order the parts come in
    table = layer.sampled({1: (routes, None), 0: (shared, owner)}, torch.arange(5), {2: torch.zeros(5, 2)})
    assert torch.equal(table, layer.linear.bias + layer.project(0, shared)[owner] + layer.project(1, routes))


@pytest.mark.parametrize(
    ("shared", "per_row", "message"),
    [
        ({0: "s", 1: "r"}, {}, r"parts \[0, 1, 2\] once each, got \[0, 1\]"),
        ({0: "s", 1: "r"}, {1: "z", 2: "z"}, r"once each, got \[0, 1, 1, 2\]"),
        ({0: "s", 1: "r"}, {2: "r"}, "part 2 has 4 features, expected 2"),
    ],
)
def test_concat_linear_sampled_refuses_a_part_missing_twice_or_misshapen(shared, per_row, message):
    layer = ConcatLinear([3, 4, 2], 6)
    x = {"s": (torch.randn(2, 3), torch.tensor([0, 1])), "r": (torch.randn(2, 4), None)}
    rows = {"z": torch.randn(2, 2), "r": torch.randn(2, 4)}
    with pytest.raises(ValueError, match=message):
        layer.sampled(
            {i: x[k] for i, k in shared.items()},
            torch.tensor([0, 1]),
            {i: rows[k] for i, k in per_row.items()},
        )


def test_tail_from_overwriting_its_input_gives_the_same_output_and_gradients():
    torch.manual_seed(0)
    mlp = ConcatMLP([3, 2], [8, 4])
    x = torch.randn(6, 3, requires_grad=True)
    kept, overwritten = mlp.head(x, torch.ones(6, 2)), mlp.head(x, torch.ones(6, 2))
    copy = kept.detach().clone()
    plain = mlp.tail_from(kept)
    fast = mlp.tail_from(overwritten, overwrite=True)
    assert torch.equal(kept, copy)  # left as it was
    assert not torch.equal(overwritten, copy)  # activated in place (some entries were negative)
    assert torch.equal(plain, fast)
    (g_plain,) = torch.autograd.grad(plain.square().sum(), x)
    (g_fast,) = torch.autograd.grad(fast.square().sum(), x)
    assert torch.equal(g_plain, g_fast)


def _straightforward_samples(model: Predictor, batch, decoder: str, seed: int) -> torch.Tensor:
    """The samples of a sampling decoder as the paper writes its MLP: on the concatenated per-sample
    inputs, every part broadcast to (B, S), drawing from the generator in the decoder's order."""
    dec = model.decoder
    g = torch.Generator().manual_seed(seed)
    enc = model.encoder(batch)
    b, s = enc.batch_size, dec.num_samples()
    expand = lambda x: x[:, None].expand(b, s, -1)  # noqa: E731
    if decoder in TRAVERSING:
        policy = dec.policy(enc)
        traversals = sample_traversals(policy, enc.start_node_mask, s, dec.config.horizon, g)
        context, _, inverse = dec.route_context(enc, traversals)
        parts = [expand(enc.motion), context[inverse]]
        if decoder == "pgp":
            parts.append(latent_samples(b, s, dec.latent_dim, context, g))
    else:
        context = dec.attention(enc.motion, enc.nodes, enc.node_mask)
        parts = [expand(enc.motion), expand(context)]
        if decoder == "goals_lv":
            scores = dec.goal_header(enc.nodes, enc.motion[:, None]).squeeze(-1)
            goals = sample_categorical(masked_log_softmax(scores, enc.node_mask).exp(), s, g)
            parts.append(latent_samples(b, s, dec.config.latent_dim, context, g))
            parts.append(enc.nodes[torch.arange(b)[:, None], goals])
        else:
            parts.append(latent_samples(b, s, dec.config.latent_dim, context, g))
    return dec.trajectory(*parts).view(b, s, dec.config.future_steps, 2)


@pytest.mark.parametrize("decoder", sorted(SAMPLING))
def test_samples_equal_the_mlp_on_concatenated_inputs(decoder, batch):
    model = small_model("gat2", decoder).set_stage("finetune").train()
    fast = model(batch, generator=torch.Generator().manual_seed(5)).samples
    slow = _straightforward_samples(model, batch, decoder, seed=5)
    torch.testing.assert_close(fast, slow, rtol=0, atol=1e-5)
    weights = torch.randn_like(slow)
    params = [p for p in model.parameters() if p.requires_grad]
    grads_fast = torch.autograd.grad((fast * weights).sum(), params, allow_unused=True)
    grads_slow = torch.autograd.grad((slow * weights).sum(), params, allow_unused=True)
    for p, a, b in zip(params, grads_fast, grads_slow, strict=True):
        if a is None or b is None:  # unused on one path: then it must have no gradient on the other
            assert all(g is None or not g.any() for g in (a, b))
            continue
        torch.testing.assert_close(a, b, rtol=0, atol=1e-4, msg=lambda m, p=p: f"{tuple(p.shape)}: {m}")


@pytest.mark.parametrize("rows", [0, 1, 63, 200, 256])
def test_concat_mlp_sampled_without_autograd_in_chunks_gives_the_same_bits(rows, monkeypatch):
    """Inference runs the samples through in chunks; the bits are those of the whole pass."""
    import predzoo.model.layers as layers

    monkeypatch.setattr(layers, "SAMPLED_CHUNK", 64)  # 200 rows: 3 chunks of 66-67; 63: one
    torch.manual_seed(0)
    mlp = ConcatMLP([3, 4, 2], [8, 8, 5])  # two hidden layers: the whole tail runs per chunk
    shared, routes, z = torch.randn(2, 3), torch.randn(5, 4), torch.randn(rows, 2)
    owner, index = torch.tensor([0, 0, 1, 1, 1]), torch.randint(0, 5, (rows,))
    whole = mlp.sampled({0: (shared, owner), 1: (routes, None)}, index, {2: z})
    with torch.no_grad():
        chunked = mlp.sampled({0: (shared, owner), 1: (routes, None)}, index, {2: z})
    assert chunked.shape == whole.shape == (rows, 5)
    assert torch.equal(chunked, whole)
    assert torch.equal(whole, mlp(shared[owner[index]], routes[index], z))
    with torch.no_grad(), pytest.raises(ValueError, match="once each"):
        mlp.sampled({0: (shared, owner)}, index, {2: z})


@pytest.mark.parametrize("decoder", sorted(SAMPLING))
def test_predictions_without_autograd_are_the_bits_of_the_autograd_pass(decoder, batch, monkeypatch):
    import predzoo.model.layers as layers

    monkeypatch.setattr(layers, "SAMPLED_CHUNK", 32)  # 40 samples × 3 targets: 3 chunks
    model = small_model("gat2", decoder).eval()
    with torch.no_grad():
        chunked = model(batch, generator=torch.Generator().manual_seed(3))
    whole = model(batch, generator=torch.Generator().manual_seed(3))
    for name in ("samples", "traj", "probs"):
        assert torch.equal(getattr(chunked, name), getattr(whole, name).detach()), name
