"""The policy header, traversal roll-outs, behaviour cloning, and the masking/sampling helpers."""

from __future__ import annotations

import dataclasses
import itertools
import math

import pytest
import torch

import predzoo.model.policy as policy_module
from predzoo.data.batch import PROXIMAL, collate
from predzoo.model import EncoderConfig
from predzoo.model.layers import (
    AttentionPool,
    masked_log_softmax,
    masked_softmax,
    sample_categorical,
    segment_log_softmax,
    unique_rows,
)
from predzoo.model.policy import (
    END,
    PolicyHeader,
    behaviour_cloning_loss,
    ground_truth_traversals,
    sample_traversals,
)
from predzoo.registry import build_predictor
from predzoo.testing import random_batch_samples


def encode(proximal: bool = True, seed: int = 0):
    torch.manual_seed(seed)
    samples = [*random_batch_samples(seed, 2), *random_batch_samples(seed + 1, 1, depth=2, branching=3)]
    batch = collate(samples)
    enc = build_predictor(EncoderConfig(proximal_edges=proximal), "pgp").encoder(batch)
    return batch, enc, PolicyHeader()(enc)


def test_outgoing_probabilities_sum_to_one_at_every_real_node():
    _, enc, pol = encode()
    b, n = enc.node_mask.shape
    total = torch.zeros(b * n).index_add(0, pol.edge_index[0], pol.edge_log_prob.exp())
    total = total + pol.end_log_prob.exp().reshape(-1) * enc.node_mask.reshape(-1)
    real = enc.node_mask.reshape(-1)
    torch.testing.assert_close(total[real], torch.ones(int(real.sum())))
    assert torch.isfinite(pol.edge_log_prob).all() and torch.isfinite(pol.end_log_prob).all()


def test_edge_scores_equal_the_mlp_on_concatenated_edge_inputs():
    """The header projects each input once where it lives and gathers per edge; that must be the
    paper's MLP on ``[h_motion, h_u, h_v, one-hot(type)]`` per edge, outputs and gradients."""
    _, enc, _ = encode()
    torch.manual_seed(1)
    header = PolicyHeader()
    nodes = enc.nodes.detach().clone().requires_grad_()
    motion = enc.motion.detach().clone().requires_grad_()
    enc = dataclasses.replace(enc, nodes=nodes, motion=motion)
    b, n = enc.node_mask.shape
    flat = nodes.reshape(b * n, -1)
    src, dst = enc.edge_index
    one_hot = torch.nn.functional.one_hot(enc.edge_type, 2).float()
    edge_ref = header.edge_mlp(motion[src // n], flat[src], flat[dst], one_hot).squeeze(-1)
    real = enc.node_mask.reshape(-1).nonzero().squeeze(-1)
    end_ref = header.end_mlp(motion[real // n], flat[real]).squeeze(-1)
    ref = segment_log_softmax(torch.cat([edge_ref, end_ref]), torch.cat([src, real]), b * n)
    pol = header(enc)
    fast = torch.cat([pol.edge_log_prob, pol.end_log_prob.reshape(-1)[real]])
    torch.testing.assert_close(fast, ref, atol=1e-5, rtol=1e-5)
    weight = torch.randn(len(ref), generator=torch.Generator().manual_seed(2))
    params = [nodes, motion, *header.parameters()]
    g_fast = torch.autograd.grad((fast * weight).sum(), params)
    g_ref = torch.autograd.grad((ref * weight).sum(), params)
    for a, r in zip(g_fast, g_ref, strict=True):
        torch.testing.assert_close(a, r, atol=1e-4, rtol=1e-4)


@pytest.mark.parametrize("proximal", [True, False])
def test_sampled_traversals_follow_existing_edges(proximal):
    _, enc, pol = encode(proximal)
    b, n = enc.node_mask.shape
    trav = sample_traversals(pol, enc.start_node_mask, 200, 15, torch.Generator().manual_seed(0))
    assert trav.shape == (b, 200, 15)
    edges = {(int(u), int(v)) for u, v in enc.edge_index.T}
    prox = {
        (int(u), int(v)) for (u, v), t in zip(enc.edge_index.T, enc.edge_type, strict=True) if t == PROXIMAL
    }
    assert bool(prox) == proximal
    for bi in range(b):
        t = trav[bi]
        assert enc.start_node_mask[bi, t[:, 0]].all()
        for row in t.tolist():
            for u, v in itertools.pairwise(row):
                if u == END:
                    assert v == END  # the end state is absorbing
                elif v != END:
                    assert (bi * n + u, bi * n + v) in edges
    # the end state is reached by some roll-outs, and some go more than one step
    assert (trav == END).any() and (trav[:, :, 1] >= 0).any()


@pytest.mark.parametrize("seed", [0, 1, 2])
def test_rollout_of_live_walkers_only_equals_stepping_every_walker(seed, monkeypatch):
    """Stepping only the walkers not yet at the end state draws the same traversals."""
    _, enc, pol = encode(seed=seed)
    mask = enc.start_node_mask.clone()
    mask[1] = False  # a batch element without start nodes: all END
    gen_fast, gen_ref = torch.Generator().manual_seed(seed), torch.Generator().manual_seed(seed)
    fast = sample_traversals(pol, mask, 300, 15, gen_fast)
    with monkeypatch.context() as m:  # the reference: every walker stepped every step
        m.setattr(policy_module, "_live_walkers", policy_module.every_walker)
        ref = sample_traversals(pol, mask, 300, 15, gen_ref)
    assert torch.equal(fast, ref)
    assert torch.equal(gen_fast.get_state(), gen_ref.get_state())  # the same draws, so later ones agree
    assert (fast[1] == END).all() and (fast[0, :, 0] >= 0).all()
    # all walkers absorbed early: the remaining steps still draw, and the result is all END after them
    short = sample_traversals(pol, torch.zeros_like(mask), 50, 15, torch.Generator().manual_seed(seed))
    assert (short == END).all()


def test_transition_table_matches_edge_probabilities():
    _, enc, pol = encode()
    next_state, prob = pol.transition_table()
    assert torch.allclose(prob.sum(-1)[enc.node_mask.reshape(-1)], torch.tensor(1.0))
    assert (prob[~enc.node_mask.reshape(-1)] == 0).all()
    assert (next_state[:, 0] == END).all()


def test_behaviour_cloning_loss_is_the_nll_of_ground_truth_edges():
    batch, enc, pol = encode()
    b, n = enc.node_mask.shape
    expected = 0.0
    edge_lp = {
        (int(u), int(v)): float(lp)
        for (u, v), lp in zip(pol.edge_index.T, pol.edge_log_prob.detach(), strict=True)
    }
    for bi, u, v in batch.gt_edges.tolist():
        expected -= float(pol.end_log_prob[bi, u].detach()) if v < 0 else edge_lp[(bi * n + u, bi * n + v)]
    loss = behaviour_cloning_loss(pol, batch.gt_edges)
    assert math.isclose(float(loss), expected / b, rel_tol=1e-5)
    loss.backward()


def test_bc_skips_edges_missing_from_the_graph():
    batch, _, pol = encode(proximal=False)
    extra = torch.tensor([[0, 0, 7]])  # (root, neighbour) is a proximal edge, dropped by this preset
    loss = behaviour_cloning_loss(pol, torch.cat([batch.gt_edges, extra]))
    assert torch.isclose(loss, behaviour_cloning_loss(pol, batch.gt_edges))


def test_ground_truth_traversals_pad_and_cut():
    seq = torch.tensor([[3, 4, -1], [1, 2, 5]])
    out = ground_truth_traversals(seq, 2, 4)
    assert out.shape == (2, 2, 4)
    assert out[0, 1].tolist() == [3, 4, -1, -1] and out[1, 0].tolist() == [1, 2, 5, -1]
    assert ground_truth_traversals(seq, 1, 2)[1, 0].tolist() == [1, 2]


def test_masked_softmax_rows_without_valid_entries_are_zero_not_nan():
    x = torch.randn(3, 4, requires_grad=True)
    mask = torch.tensor([[True, False, True, False], [False] * 4, [True] * 4])
    w = masked_softmax(x, mask)
    assert torch.equal(w[1], torch.zeros(4)) and (w[0, ~mask[0]] == 0).all()
    torch.testing.assert_close(w[2], x[2].softmax(-1))
    lp = masked_log_softmax(x, mask)
    assert not torch.isnan(lp).any() and torch.isneginf(lp[1]).all()
    (w.sum() + lp[mask].sum()).backward()
    assert torch.isfinite(x.grad).all()


def test_segment_log_softmax_normalises_each_group():
    x = torch.randn(7)
    index = torch.tensor([0, 0, 2, 2, 2, 3, 0])
    lp = segment_log_softmax(x, index, 5)
    for g in (0, 2, 3):
        torch.testing.assert_close(lp[index == g], x[index == g].log_softmax(-1))


def test_sample_categorical_never_draws_zero_weight_entries():
    g = torch.Generator().manual_seed(0)
    probs = torch.tensor([[0.0, 0.5, 0.0, 0.5], [0.0, 0.0, 0.0, 1.0], [0.2, 0.0, 0.8, 0.0]])
    draws = sample_categorical(probs, 5000, g)
    assert (probs.gather(1, draws) > 0).all()
    frac = (draws[2] == 2).float().mean()
    assert 0.75 < float(frac) < 0.85
    wide = torch.zeros(2, 40)
    wide[:, 39] = 1.0
    assert (sample_categorical(wide, 100, g) == 39).all()


def test_unique_rows_agrees_with_torch_unique():
    g = torch.Generator().manual_seed(0)
    x = torch.randint(-1, 5, (500, 9), generator=g)
    x = torch.cat([x, x[:100]])
    rows, inverse = unique_rows(x)
    ref = torch.unique(x, dim=0)
    assert rows.shape == ref.shape
    assert torch.equal(rows[inverse], x)
    assert torch.equal(torch.unique(rows, dim=0), ref)
    big = torch.randint(-1, 3000, (200, 40), generator=g)  # several words per row
    rows, inverse = unique_rows(big)
    assert torch.equal(rows[inverse], big) and len(rows) == len(torch.unique(big, dim=0))


@pytest.mark.parametrize("with_positions", [True, False])
def test_attention_along_paths_equals_attention_over_gathered_nodes(with_positions):
    torch.manual_seed(0)
    pool = AttentionPool(8, 6, embed_dim=16, num_heads=4)
    query, nodes = torch.randn(3, 8), torch.randn(3, 5, 6)
    paths = torch.tensor([[0, 1, 4, -1], [2, -1, -1, -1], [3, 3, 0, 1], [-1, -1, -1, -1]])
    owner = torch.tensor([0, 2, 1, 1])
    positions = torch.randn(4, 6) if with_positions else None
    fast = pool.along_paths(query, nodes, paths, owner, positions)
    keys = nodes[owner[:, None], paths.clamp_min(0)] + (positions if with_positions else 0.0)
    slow = pool(query[owner], keys, paths >= 0)
    torch.testing.assert_close(fast, slow)
    assert torch.equal(fast[3], torch.zeros(16))  # a path without nodes has no context
