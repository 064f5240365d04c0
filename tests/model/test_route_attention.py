"""The fast route attention (``AttentionPool.along_paths``) against the straightforward one.

The reference copies each path's node encodings, adds the positional code and runs the plain
multi-head attention over them: exactly what PGP's aggregator does, and easy to check by eye. The fast
path (one table row of exp-weighted values per used (owner, node, position), one ``embedding_bag`` sum
per path) must give the same outputs (1e-5) and the same gradients (1e-4) on random paths, on
traversals of the fixture dataroot, and on the edge cases: a single-node graph, traversals that stop at
the start node, padded nodes and positions, paths with no node at all, and scores so far apart that the
shared exponent underflows.
"""

from __future__ import annotations

import pytest
import torch
from torch import Tensor

from predzoo.data.batch import collate
from predzoo.model.layers import AttentionPool, sinusoidal_positions
from predzoo.model.policy import sample_traversals
from predzoo.registry import build_predictor
from predzoo.testing import random_batch_samples, reference_along_paths

TOL_OUT = {"atol": 1e-5, "rtol": 1e-5}
TOL_GRAD = {"atol": 1e-4, "rtol": 1e-4}


def _grads(fn, tensors: list[Tensor], pool: AttentionPool, weight: Tensor) -> tuple[Tensor, list[Tensor]]:
    for t in [*tensors, *pool.parameters()]:
        t.grad = None
    out = fn()
    (out * weight).sum().backward()
    return out.detach(), [t.grad.clone() for t in [*tensors, *pool.parameters()]]


def assert_equivalent(
    pool: AttentionPool, query: Tensor, nodes: Tensor, paths: Tensor, owner: Tensor, positions: Tensor | None
) -> None:
    query = query.detach().clone().requires_grad_()
    nodes = nodes.detach().clone().requires_grad_()
    inputs = [query, nodes]
    if positions is not None:
        positions = positions.detach().clone().requires_grad_()
        inputs.append(positions)
    weight = torch.randn(paths.shape[0], pool.embed_dim, generator=torch.Generator().manual_seed(1))
    fast, fast_grads = _grads(
        lambda: pool.along_paths(query, nodes, paths, owner, positions), inputs, pool, weight
    )
    ref, ref_grads = _grads(
        lambda: reference_along_paths(pool, query, nodes, paths, owner, positions), inputs, pool, weight
    )
    torch.testing.assert_close(fast, ref, **TOL_OUT)
    for a, b in zip(fast_grads, ref_grads, strict=True):
        torch.testing.assert_close(a, b, **TOL_GRAD)
    empty = ~(paths >= 0).any(-1)
    assert torch.count_nonzero(fast[empty]) == 0  # a path without nodes has no context


def _pool(seed: int = 0, key_dim: int = 6) -> AttentionPool:
    torch.manual_seed(seed)
    return AttentionPool(8, key_dim, embed_dim=16, num_heads=4)


@pytest.mark.parametrize("with_positions", [True, False])
def test_random_paths(with_positions):
    """Random owners and paths, −1 anywhere in a path (not only as a suffix), repeated nodes."""
    g = torch.Generator().manual_seed(0)
    pool = _pool()
    b, n, h, p = 4, 9, 7, 300
    query, nodes = torch.randn(b, 8, generator=g), torch.randn(b, n, 6, generator=g)
    paths = torch.randint(-1, n, (p, h), generator=g)
    paths[::5, 3:] = -1  # short paths
    paths[7] = -1  # no node at all
    owner = torch.randint(0, b, (p,), generator=g)
    positions = torch.randn(h + 3, 6, generator=g) if with_positions else None  # longer than H: cut
    assert_equivalent(pool, query, nodes, paths, owner, positions)


def test_single_node_graph_and_stop_at_start():
    """A batch element whose graph has one node; traversals that end right at their start node."""
    g = torch.Generator().manual_seed(2)
    pool = _pool(1)
    query, nodes = torch.randn(2, 8, generator=g), torch.randn(2, 1, 6, generator=g)
    paths = torch.tensor([[0, -1, -1, -1], [0, 0, -1, -1], [-1, -1, -1, -1], [0, -1, -1, -1]])
    owner = torch.tensor([0, 0, 1, 1])
    assert_equivalent(pool, query, nodes, paths, owner, torch.randn(4, 6, generator=g))


def test_padding_nodes_and_positions():
    """Padded node rows (zero encodings, as the encoder leaves them) never visited; −1-padded suffixes;
    a batch element without any path."""
    g = torch.Generator().manual_seed(3)
    pool = _pool(2)
    query, nodes = torch.randn(3, 8, generator=g), torch.randn(3, 6, 6, generator=g)
    nodes[1, 2:] = 0.0  # element 1 has two real nodes
    paths = torch.tensor([[0, 1, -1, -1, -1], [1, 0, 1, -1, -1], [5, 4, 3, 2, 1], [2, -1, -1, -1, -1]])
    owner = torch.tensor([1, 1, 0, 0])  # element 2 owns nothing
    assert_equivalent(pool, query, nodes, paths, owner, sinusoidal_positions(5, 6))


def test_paths_without_any_node():
    """P > 0 paths, none with a node: zero contexts, and the same (zero) gradients as the reference,
    so every parameter takes part in the graph (as DDP without ``find_unused_parameters`` needs)."""
    g = torch.Generator().manual_seed(5)
    pool = _pool(4)
    query, nodes = torch.randn(2, 8, generator=g), torch.randn(2, 3, 6, generator=g)
    paths, owner = torch.full((4, 5), -1), torch.tensor([0, 1, 1, 0])
    assert_equivalent(pool, query, nodes, paths, owner, sinusoidal_positions(5, 6))


def test_no_paths_at_all():
    pool = _pool()
    out = pool.along_paths(
        torch.randn(2, 8), torch.randn(2, 3, 6), torch.full((0, 4), -1), torch.zeros(0).long()
    )
    assert out.shape == (0, 16)


@pytest.mark.parametrize("source", ["fixture", "random-scenes"])
def test_traversals_of_real_batches(source, fixture_root):
    """PGP's own route attention on its own sampled traversals (as in fine-tuning) and ground truth."""
    if source == "fixture":
        from predzoo_plugins.datasets.nuscenes.adapter import NuScenesAdapter, SkipSample

        from predzoo.synth.fixture import VERSION

        adapter, samples = NuScenesAdapter(fixture_root, VERSION), []
        for token in adapter.split_tokens("mini_train"):
            try:
                samples.append(adapter.build(token)[0])
            except SkipSample:
                continue
            if len(samples) == 8:
                break
    else:
        samples = [*random_batch_samples(0, 3, depth=3), *random_batch_samples(1, 2, num_agents=0, depth=1)]
    batch = collate(samples)
    torch.manual_seed(0)
    model = build_predictor("gat2", "pgp", train_samples=60, eval_samples=60)
    with torch.no_grad():
        enc = model.encoder(batch)
        policy = model.decoder.policy(enc)
    traversals = sample_traversals(policy, enc.start_node_mask, 60, 15, torch.Generator().manual_seed(0))
    b, s, h = traversals.shape
    gt = batch.gt_node_seq[:, :h].clamp_min(-1)
    gt = torch.nn.functional.pad(gt, (0, h - gt.shape[1]), value=-1)
    paths = torch.cat([traversals.reshape(b * s, h), gt], 0)
    owner = torch.cat([torch.arange(b).repeat_interleave(s), torch.arange(b)])
    assert_equivalent(model.decoder.attention, enc.motion, enc.nodes, paths, owner, model.decoder.positions)


@pytest.mark.parametrize("dtype", [torch.float32, torch.float64])
def test_scores_far_apart_underflow_and_are_recomputed(dtype):
    """Two owners; some of owner 0's paths have scores ~1000 below its peak, so every exp-weight of
    theirs underflows to zero in the shared table, and they must still get their exact context (with
    position codes, beside paths that do not underflow)."""
    g = torch.Generator().manual_seed(4)
    pool = _pool(3).to(dtype)
    query, nodes = torch.randn(2, 8, generator=g, dtype=dtype), torch.randn(2, 4, 6, generator=g, dtype=dtype)
    with torch.no_grad():  # scores of node 0 ≫ those of nodes 2, 3: q·W_k h differs by ~1000
        pool.q_proj.weight.zero_()
        pool.q_proj.bias.fill_(1.0)
        pool.k_proj.weight[:, 0] = 1.0
    nodes[0, :, 0] = torch.tensor([500.0, 0.0, -500.0, -490.0], dtype=dtype)
    paths = torch.tensor([[0, 1, -1], [2, 3, -1], [3, -1, -1], [1, 2, 3], [-1, 2, 3], [0, 1, 2]])
    owner = torch.tensor([0, 0, 0, 0, 0, 1])
    positions = sinusoidal_positions(3, 6).to(dtype)
    assert_equivalent(pool, query, nodes, paths, owner, positions)
    assert torch.isfinite(pool.along_paths(query, nodes, paths, owner, positions)).all()
