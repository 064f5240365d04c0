"""The shared encoder: exact masking, batch independence, and the ablation switches."""

from __future__ import annotations

import dataclasses

import numpy as np
import pytest
import torch

from predzoo.data.batch import PROXIMAL, SUCCESSOR, collate
from predzoo.model import Encoder, EncoderConfig
from predzoo.model.encoder import AgentNodeAttention, SequenceEncoder, boundary_flags
from predzoo.registry import build_predictor
from predzoo.schema import SceneSample
from predzoo.testing import random_batch_samples


def mixed_samples() -> list[SceneSample]:
    """Samples of different sizes, so the batch has padded agents, nodes and poses."""
    return [
        *random_batch_samples(0, 1, num_agents=6, depth=3),
        *random_batch_samples(1, 1, num_agents=2, depth=2),
        *random_batch_samples(2, 1, num_agents=0, depth=3),
    ]


@pytest.fixture(scope="module")
def encoder() -> Encoder:
    torch.manual_seed(0)
    return build_predictor(EncoderConfig(), "pgp").encoder.eval()


def test_shapes_and_padded_rows_are_zero(encoder):
    batch = collate(mixed_samples())
    out = encoder(batch)
    b, n = batch.node_mask.shape
    assert out.motion.shape == (b, 32) and out.nodes.shape == (b, n, 32)
    assert torch.count_nonzero(out.nodes[~batch.node_mask]) == 0
    assert torch.isfinite(out.nodes).all() and torch.isfinite(out.motion).all()
    assert out.start_node_mask.any(-1).all()


def test_batched_equals_per_sample(encoder):
    samples = mixed_samples()
    batched = encoder(collate(samples))
    for i, s in enumerate(samples):
        alone = encoder(collate([s]))
        n = s.num_nodes
        torch.testing.assert_close(batched.nodes[i, :n], alone.nodes[0, :n], atol=1e-5, rtol=1e-5)
        torch.testing.assert_close(batched.motion[i], alone.motion[0], atol=1e-5, rtol=1e-5)


def _perturbed(batch, **fields):
    return dataclasses.replace(batch, **fields)


def test_padding_and_masked_agents_have_no_influence(encoder):
    torch.manual_seed(1)
    batch = collate(mixed_samples())
    base = encoder(batch)

    agents = batch.agent_hist.clone()
    agents[~batch.agent_hist_mask] = (
        torch.randn_like(agents[~batch.agent_hist_mask]) * 50
    )  # padded slots/steps
    nodes = batch.node_feats.clone()
    nodes[~batch.node_pose_mask] = torch.randn_like(nodes[~batch.node_pose_mask]) * 50  # padded nodes/poses
    target = batch.target_hist.clone()
    target[0, 0] += 100.0
    mask = batch.target_hist_mask.clone()
    mask[0, 0] = False  # a masked target step
    for changed in (
        _perturbed(batch, agent_hist=agents),
        _perturbed(batch, node_feats=nodes),
        _perturbed(batch, target_hist=target, target_hist_mask=mask),
    ):
        out = encoder(changed)
        if changed.target_hist is target:
            # the masked step is gone: compare with the same mask and the original values
            out_ref = encoder(_perturbed(batch, target_hist_mask=mask))
            assert torch.equal(out.motion, out_ref.motion)
            continue
        assert torch.equal(out.nodes, base.nodes)
        assert torch.equal(out.motion, base.motion)


def test_agent_near_no_node_has_no_influence(encoder):
    batch = collate(mixed_samples())
    a = int(batch.agent_node_mask[0].any(0).nonzero()[0])  # an agent near some node of sample 0
    agents = batch.agent_hist.clone()
    agents[0, a] += torch.randn_like(agents[0, a]) * 20
    # an allowed agent matters ...
    assert not torch.equal(encoder(_perturbed(batch, agent_hist=agents)).nodes, encoder(batch).nodes)
    # ... and once no node may attend to it, it has no influence at all
    allowed = batch.agent_node_mask.clone()
    allowed[0, :, a] = False
    base = encoder(_perturbed(batch, agent_node_mask=allowed))
    out = encoder(_perturbed(batch, agent_node_mask=allowed, agent_hist=agents))
    assert torch.equal(out.nodes, base.nodes)


def test_node_without_agents_gets_zero_context():
    attn = AgentNodeAttention(8)
    nodes, agents = torch.randn(2, 3, 8), torch.randn(2, 4, 8)
    mask = torch.zeros(2, 3, 4, dtype=torch.bool)
    mask[0, 0, :2] = True
    out = attn(nodes, agents, mask)
    expected = torch.nn.functional.leaky_relu(attn.mix(nodes, torch.zeros_like(nodes)))
    assert torch.isfinite(out).all()
    torch.testing.assert_close(out[1], expected[1])
    torch.testing.assert_close(out[0, 1:], expected[0, 1:])
    out.sum().backward()
    assert all(torch.isfinite(p.grad).all() for p in attn.parameters() if p.grad is not None)


def test_sequence_encoder_uses_last_valid_step_only():
    enc = SequenceEncoder(3, 4, 5)
    x = torch.randn(2, 6, 3)
    mask = torch.tensor([[True] * 4 + [False] * 2, [False, True, True, False, True, False]])
    out = enc(x, mask)
    ref0 = enc(x[:1, :4], torch.ones(1, 4, dtype=torch.bool))
    ref1 = enc(x[1:, [1, 2, 4]], torch.ones(1, 3, dtype=torch.bool))
    torch.testing.assert_close(out, torch.cat([ref0, ref1]))
    assert torch.equal(enc(x, torch.zeros_like(mask)), torch.zeros(2, 5))


def test_sample_without_nodes_or_agents_is_finite():
    s = random_batch_samples(3, 1)[0]
    empty = dataclasses.replace(
        s,
        agent_hist=np.zeros((0, 5, 6), np.float32),
        agent_hist_mask=np.zeros((0, 5), bool),
        node_poses=np.zeros((0, 5), np.float32),
        node_lengths=np.zeros(0, np.int64),
        succ_edges=np.zeros((0, 2), np.int64),
        prox_edges=np.zeros((0, 2), np.int64),
        agent_node_pairs=np.zeros((0, 2), np.int64),
        start_nodes=np.zeros(0, np.int64),
        gt_node_seq=np.zeros(0, np.int64),
        gt_edges=np.zeros((0, 2), np.int64),
    )
    empty.validate()
    batch = collate([*random_batch_samples(4, 2), empty])
    for decoder in ("pgp", "goals_lv", "mtp"):
        torch.manual_seed(0)
        model = (
            build_predictor("gat2", decoder, train_samples=20, eval_samples=20) if decoder != "mtp" else None
        )
        model = model or build_predictor("gat2", decoder)
        for stage in ("pretrain", "finetune"):
            pred = model.set_stage(stage)(batch, generator=torch.Generator().manual_seed(0))
            losses = model.loss(batch, pred)
            losses["total"].backward()
            assert torch.isfinite(pred.traj).all() and torch.isfinite(pred.probs).all()
            assert all(torch.isfinite(v) for v in losses.values())
            assert all(torch.isfinite(p.grad).all() for p in model.parameters() if p.grad is not None)
            if pred.traversals is not None:
                assert (pred.traversals[2] == -1).all()


@pytest.mark.parametrize("proximal", [True, False])
def test_proximal_switch_filters_edges(proximal):
    batch = collate(random_batch_samples(0, 2))
    enc = build_predictor(
        EncoderConfig(proximal_edges=proximal, graph_layer="none", num_layers=1), "pgp"
    ).encoder
    out = enc(batch)
    assert bool((out.edge_type == PROXIMAL).any()) == proximal
    assert out.edge_index.shape[1] == out.edge_type.shape[0]


def test_attention_switch_drops_agent_modules():
    enc = build_predictor(
        EncoderConfig(agent_attention=False, graph_layer="none", num_layers=1), "pgp"
    ).encoder
    assert not hasattr(enc, "agent_encoder")
    batch = collate(mixed_samples())
    agents = batch.agent_hist + 5.0
    assert torch.equal(enc(batch).nodes, enc(_perturbed(batch, agent_hist=agents)).nodes)


def test_boundary_flag_marks_nodes_without_a_successor_in_the_crop():
    samples = mixed_samples()
    batch = collate(samples)
    flags = boundary_flags(batch)
    for i, s in enumerate(samples):
        leaves = set(np.arange(s.num_nodes)) - set(s.succ_edges[:, 0].tolist())
        assert set(np.flatnonzero(flags[i].numpy()).tolist()) == leaves
    assert not flags[~batch.node_mask].any()


def test_boundary_flag_is_off_by_default_and_read_when_on():
    torch.manual_seed(0)
    plain = build_predictor(EncoderConfig(graph_layer="none", num_layers=0), "pgp").encoder.eval()
    assert plain.node_encoder.embed.in_features == 5
    torch.manual_seed(0)
    flagged = build_predictor(
        EncoderConfig(graph_layer="none", num_layers=0, boundary_flag=True), "pgp"
    ).encoder.eval()
    assert flagged.node_encoder.embed.in_features == 6
    batch = collate(random_batch_samples(3, 1, depth=3))
    # drop one node's successor edges: it becomes a boundary node, which only the flagged encoder sees
    # (no graph layers, so the edges themselves reach neither encoder)
    succ = batch.edge_type == SUCCESSOR
    keep = ~(succ & (batch.edge_index[0] == batch.edge_index[0, succ][0]))
    assert (
        boundary_flags(
            cut := _perturbed(batch, edge_index=batch.edge_index[:, keep], edge_type=batch.edge_type[keep])
        ).sum()
        == boundary_flags(batch).sum() + 1
    )
    with torch.no_grad():
        assert torch.equal(plain(batch).nodes, plain(cut).nodes)
        assert not torch.equal(flagged(batch).nodes, flagged(cut).nodes)
